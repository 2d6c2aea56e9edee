"""End-to-end recognition scoring on a Test tier: the recognizer's own segmenter and metric
measurement on every image, each ground-truth instance matched to at most one recognition.

Protocol (what `score_endtoend` computes):
- `recognizer.recognize(frame)` on every image of the tier (its segmenter, its measurement).
- Matching, per image: the (G, R) mask-IoU matrix of ground-truth instances against
  recognitions; pairs with IoU >= `iou_thr` (0.5) are taken greedily in decreasing IoU, each
  instance and each recognition at most once (`match_by_iou`). Ground-truth masks do not
  overlap, so at IoU >= 0.5 a recognition can match only one instance and greedy is exact
  unless two recognitions overlap the same instance (then the better one wins).
- An instance is correct when its matched recognition's fine class is its class; a missed
  instance (no match) counts wrong. A recognition that matches no instance (a false
  detection) does not count for or against accuracy; it is counted in `n_unmatched`.
- Localisation recall = matched instances / instances.
- Beside it, ground-truth-mask accuracy on the same images: `recognizer.recognize_detections`
  on each instance's annotated mask (an uncroppable mask counts wrong).
- Unseen2: the same numbers restricted to the tier's probe classes (categories with
  role "probe" in annotations.json; the tier says which, not the simulator).

Reads the tier through perception.benchmark.dataset (16-bit millimetre depth -> metres).
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Sequence

import numpy as np
from tqdm import tqdm

from perception.benchmark.dataset import ImageTier, Instance
from perception.benchmark.layout import LayoutError
from perception.benchmark.metrics import mask_iou_matrix
from perception.frames import Detection, RGBDFrame
from perception.preprocess import mask_box

if TYPE_CHECKING:
    from perception.recognizer import Recognition, Recognizer

IOU_THR = 0.5
MISSED = "missed"          # the confusion column of an instance no recognition matched


@dataclass(frozen=True)
class InstanceRecord:
    """One ground-truth instance and what the recognizer made of it.

    predicted: fine class of the matched recognition, None when missed; iou: mask IoU of that
    match (0.0 when missed); fused / margin: whether size evidence was added and the appearance
    margin (None when missed); extents_m: measured (major, minor) extents in metres, None when
    missed or unreliable (then unreliable_reason says why); gt_predicted / gt_extents_m: the
    fine class and extents from the annotated mask (recognize_detections), None when its crop
    cannot be made (or, for the extents, its measurement is unreliable)."""

    image_id: int
    file_name: str
    ann_id: int
    true_class: str
    predicted: str | None
    iou: float
    fused: bool | None
    margin: float | None
    extents_m: tuple[float, float] | None
    unreliable_reason: str | None
    gt_predicted: str | None
    gt_extents_m: tuple[float, float] | None = None

    @property
    def correct(self) -> bool:
        return self.predicted == self.true_class

    @property
    def gt_correct(self) -> bool:
        return self.gt_predicted == self.true_class

    @property
    def outcome(self) -> str:
        """The confusion column: the predicted class or MISSED."""
        return MISSED if self.predicted is None else self.predicted


@dataclass
class EndToEndResult:
    """Per-instance records of one tier under one recognizer, plus the counts that are not
    per instance (images, recognitions, unmatched recognitions), the tier's probe classes,
    the tier's classes the recognizer does not know, and timing (seconds, this machine)."""

    records: list[InstanceRecord]
    probes: tuple[str, ...]
    n_images: int
    n_recognitions: int
    n_unmatched: int
    unknown_classes: tuple[str, ...] = ()
    support_k: int | None = None
    timing_s: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-ready numbers (see `summarise`) with the tier-level counts and timing."""
        out = summarise(self.records, self.probes)
        out.update(n_images=self.n_images, n_recognitions=self.n_recognitions, n_unmatched=self.n_unmatched,
                   unknown_classes=list(self.unknown_classes), support_k=self.support_k, timing_s=dict(self.timing_s))
        return out

    def to_dict(self) -> dict:
        """{"summary": ..., "records": [...]} (plain JSON)."""
        return {"summary": self.summary(), "records": [asdict(r) for r in self.records]}


# ---------------------------------------------------------------- matching
def match_by_iou(ious: np.ndarray, thr: float = IOU_THR) -> dict[int, tuple[int, float]]:
    """One-to-one greedy matching on a (G, R) IoU matrix (ground truth x recognitions): every
    pair with IoU >= thr, in decreasing IoU (ties: lower instance, then lower recognition
    index), is taken when neither side is taken yet. Returns {instance: (recognition, iou)}."""
    ious = np.asarray(ious, float)
    if ious.ndim != 2:
        raise ValueError(f"IoU matrix must be 2-D (instances x recognitions), got shape {ious.shape}")
    g_idx, r_idx = np.nonzero(ious >= thr)
    order = np.lexsort((r_idx, g_idx, -ious[g_idx, r_idx]))
    out: dict[int, tuple[int, float]] = {}
    used: set[int] = set()
    for k in order:
        g, r = int(g_idx[k]), int(r_idx[k])
        if g not in out and r not in used:
            out[g] = (r, float(ious[g, r]))
            used.add(r)
    return out


# ---------------------------------------------------------------- scoring
def _rate(num: int, den: int) -> float:
    return num / den if den else float("nan")


def _group(records: Sequence[InstanceRecord]) -> dict:
    n = len(records)
    return {"n": n, "accuracy": _rate(sum(r.correct for r in records), n),
            "gt_mask_accuracy": _rate(sum(r.gt_correct for r in records), n),
            "localisation_recall": _rate(sum(r.predicted is not None for r in records), n),
            "missed": sum(r.predicted is None for r in records)}


def summarise(records: Sequence[InstanceRecord], probes: Iterable[str] = ()) -> dict:
    """Scores of per-instance records (missed = wrong):

    overall / gt_mask_overall / localisation_recall / n_instances / n_matched;
    per_class: one row per true class, worst end-to-end accuracy first (ties: worse GT-mask
    accuracy, then name), each {class, n, accuracy, gt_mask_accuracy, localisation_recall,
    missed, top_confusion: [outcome, count] of the most common wrong outcome or None};
    confusion: {true: {predicted or "missed": count}}; unseen2: the same restricted to
    `probes` (classes, n, accuracy, gt_mask_accuracy, localisation_recall, confusion)."""
    probes = tuple(probes)
    by_class: dict[str, list[InstanceRecord]] = {}
    for r in records:
        by_class.setdefault(r.true_class, []).append(r)
    confusion = {c: dict(sorted(Counter(r.outcome for r in rs).items())) for c, rs in sorted(by_class.items())}
    rows = []
    for c, rs in by_class.items():
        wrong = Counter(r.outcome for r in rs if not r.correct)
        top = min(wrong.items(), key=lambda kv: (-kv[1], kv[0])) if wrong else None
        rows.append({"class": c, **_group(rs), "top_confusion": None if top is None else [top[0], top[1]]})
    rows.sort(key=lambda row: (row["accuracy"], row["gt_mask_accuracy"], row["class"]))
    all_ = _group(records)
    probe_recs = [r for r in records if r.true_class in probes]
    return {"n_instances": all_["n"], "n_matched": all_["n"] - all_["missed"], "overall": all_["accuracy"],
            "gt_mask_overall": all_["gt_mask_accuracy"], "localisation_recall": all_["localisation_recall"],
            "per_class": rows, "confusion": confusion,
            "unseen2": {"classes": list(probes), **_group(probe_recs),
                        "confusion": {c: confusion[c] for c in probes if c in confusion}}}


# ---------------------------------------------------------------- the tier
def open_test_tier(path: str | Path) -> ImageTier:
    """The Test tier at `path`: a benchmark root holding Test/, or the Test folder itself."""
    path = Path(path)
    if (path / "annotations.json").is_file():
        return ImageTier(path.parent, path.name)
    if (path / "Test" / "annotations.json").is_file():
        return ImageTier(path, "Test")
    hint = (" (its rgb/ exists: the render may be unfinished; run the same `caliper-cell tiers` command again to "
            "complete it)" if (path / "rgb").is_dir() or (path / "Test" / "rgb").is_dir() else "")
    raise LayoutError(f"{path} is not a Test tier: neither {path}/annotations.json nor {path}/Test/annotations.json "
                      f"exists{hint}; render one with `caliper-cell tiers --only Test --seed S --out DIR` and pass DIR")


def tier_probes(tier: ImageTier) -> tuple[str, ...]:
    """Probe classes of a tier: its categories with role "probe", in category-id order."""
    return tuple(c["name"] for _, c in sorted(tier.categories.items()) if c.get("role") == "probe")


def _box_xyxy(mask: np.ndarray) -> np.ndarray:
    return np.array(mask_box(mask), np.float64) if np.any(mask) else np.zeros(4)


def _extents(recognition: Recognition) -> tuple[float, float] | None:
    ext = recognition.extents_m
    return None if ext is None else (float(ext[0]), float(ext[1]))


def gt_mask_recognitions(recognizer: Recognizer, frame: RGBDFrame,
                         instances: Sequence[Instance]) -> list[Recognition | None]:
    """The recognition of each instance's annotated mask (recognize_detections), None where the
    recognizer skips the mask (no crop can be made). One batched call; when the recognizer
    skips some, each mask is recognised alone so that answers stay with their instances."""
    dets = [Detection(_box_xyxy(i.mask), i.mask, i.coarse, 1.0) for i in instances]
    if not dets:
        return []
    out = recognizer.recognize_detections(frame, dets)
    if len(out) == len(dets):
        return list(out)
    singles = [recognizer.recognize_detections(frame, [d]) for d in dets]
    return [s[0] if s else None for s in singles]


def score_endtoend(recognizer: Recognizer, tier: ImageTier | str | Path, iou_thr: float = IOU_THR, progress: bool = True,
                   desc: str = "end-to-end Test") -> EndToEndResult:
    """Run `recognizer.recognize` (a perception.Recognizer, any inventory) on every image of
    `tier` (an ImageTier, or a path for `open_test_tier`), match and score as the module
    docstring says, with the ground-truth-mask pass on the same images."""
    if not isinstance(tier, ImageTier):
        tier = open_test_tier(tier)
    records: list[InstanceRecord] = []
    n_rec = n_unmatched = 0
    timing: Counter[str] = Counter()
    for rec in tqdm(tier.records, desc=desc, disable=not progress):
        t0 = time.perf_counter()
        frame = tier.frame(rec)
        inst = tier.instances(rec)
        t1 = time.perf_counter()
        recs = recognizer.recognize(frame)
        t2 = time.perf_counter()
        for stage, s in recognizer.last_timing.items():
            timing[f"recognize_{stage}"] += s
        on_gt = gt_mask_recognitions(recognizer, frame, inst)
        t3 = time.perf_counter()
        match = match_by_iou(mask_iou_matrix([r.mask for r in recs], [i.mask for i in inst]).T, iou_thr)
        n_rec += len(recs)
        n_unmatched += len(recs) - len(match)
        name = Path(rec.info.get("file_name", rec.rgb_path.name)).name
        for g, (i, gt) in enumerate(zip(inst, on_gt)):
            gt_fields = (None, None) if gt is None else (gt.fine_class, _extents(gt))
            if g in match:
                r, u = match[g]
                hit = recs[r]
                records.append(InstanceRecord(rec.image_id, name, i.ann_id, i.cls, hit.fine_class, u, hit.fused,
                                              hit.margin, _extents(hit), hit.unreliable_reason, *gt_fields))
            else:
                records.append(InstanceRecord(rec.image_id, name, i.ann_id, i.cls, None, 0.0, None, None, None, None,
                                              *gt_fields))
        timing["read"] += t1 - t0
        timing["recognize"] += t2 - t1
        timing["gt_mask_recognize"] += t3 - t2
        timing["match"] += time.perf_counter() - t3
    n = max(len(tier.records), 1)
    timing_s = {k: float(v) for k, v in timing.items()}
    timing_s["recognize_per_image"] = timing_s.get("recognize", 0.0) / n
    unknown = sorted({r.true_class for r in records} - set(recognizer.class_names))
    return EndToEndResult(records, tier_probes(tier), len(tier.records), n_rec, n_unmatched, tuple(unknown),
                          recognizer.inventory.manifest["support"]["k"], timing_s)
