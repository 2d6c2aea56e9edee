"""Training-free enrollment (Sec. 4.6): a new class from K RGB-D images with masks.

The frozen backbone and head embed the masked crops (the support pool); the same metric
measurement as inference gives the live size profile. No parameter is updated, and the
existing banks are not rewritten.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from perception.bank import SupportBank
from perception.embed import Embedder
from perception.errors import InventoryError
from perception.frames import RGBDFrame
from perception.geometry import MeasureParams, Measurement, measure
from perception.inventory import Inventory
from perception.size_profile import SizeProfile


@dataclass(frozen=True)
class EnrollmentReport:
    """What enrollment did: class name, support views, reliable measurements, the profile and
    the reasons of the unreliable ones."""

    name: str
    n_support: int
    n_reliable: int
    profile: SizeProfile | None
    unreliable_reasons: tuple[str, ...]


def measure_views(frames: Sequence[RGBDFrame], masks: Sequence[np.ndarray],
                  params: MeasureParams = MeasureParams()) -> list[Measurement]:
    return [measure(f.depth, m, f.intrinsics, params) for f, m in zip(frames, masks)]


def enroll_class(inventory: Inventory, embedder: Embedder, name: str, coarse: str,
                 frames: Sequence[RGBDFrame], masks: Sequence[np.ndarray], source: str = "enroll",
                 measure_params: MeasureParams = MeasureParams(), require_size: bool = True,
                 provenance: dict | None = None,
                 appearance_only: Sequence[tuple[np.ndarray, np.ndarray]] = ()) -> EnrollmentReport:
    """Enroll `name` (coarse category `coarse`) from frames[i] with part mask masks[i].

    appearance_only: more (rgb H x W x 3 uint8, bool mask) views that join the support pool
    (tagged `source`-lamp) but not the size profile: the same views under other lamps, whose
    depth is the originals' and would count each measurement twice.

    Raises InventoryError if the embedder is not the inventory's backbone/head, if the lists
    differ in length or are empty, or (require_size) if no view gives a reliable measurement;
    with require_size=False such a class gets no profile and fusion treats every detection's
    size as unreliable while it is deployed."""
    if len(frames) != len(masks) or len(frames) == 0:
        raise InventoryError(f"enrollment needs one mask per image and at least one image, got {len(frames)} "
                             f"images and {len(masks)} masks")
    inventory.check_backbone(embedder.backbone.identity)
    head = inventory.manifest["head"]
    if (head and head["sha256"] != embedder.head.sha256) or (not head and embedder.head.sha256 is not None):
        raise InventoryError("the embedder's head is not this inventory's head; load it with "
                             "Recognizer.load(inventory_dir) and enroll through it")
    emb = np.concatenate([embedder.embed_masks(f.rgb, [m]) for f, m in zip(frames, masks)])
    extra = [embedder.embed_masks(rgb, [m]) for rgb, m in appearance_only]
    meas = measure_views(frames, masks, measure_params)
    reliable = [m for m in meas if m.reliable]
    reasons = tuple(m.reason for m in meas if not m.reliable)
    if reliable:
        profile = SizeProfile.from_measurements(reliable)
    elif require_size:
        raise InventoryError(f"no enrollment view of {name!r} gave a reliable size ({'; '.join(sorted(set(reasons)))}); "
                             "capture views with valid depth on the part, or pass require_size=False")
    else:
        profile = None
    bank = SupportBank(np.concatenate([emb, *extra]), np.array([source] * len(emb) + [f"{source}-lamp"] * len(extra)))
    inventory.add_class(name, coarse, bank, profile,
                        dict(provenance or {}, views=len(frames), reliable_sizes=len(reliable), source=source))
    return EnrollmentReport(name, len(bank), len(reliable), profile, reasons)
