"""Teaching a part on the cell: the wrist camera circles one part, masks every view and enrolls it.

The routine (`TeachRoutine.run`), on the simulated or the real cell alike:
1. home, capture, segment: exactly one part must be on the table (none or several: refused, with
   what was seen); its back-projected point p_base (base frame, m) is the centre of the views;
2. the view set (`view_poses`): `azimuths` camera positions around the part at each elevation,
   the camera `distance_m` from p_base looking at it (inside the D455's depth range: its Min-Z
   0.52 m plus the part's height to spare), image x kept along home's x as far as the tilt allows
   (the wrist turns least). Each view is solved by IK and checked as a resting pose
   (PlanChecker.check_configuration); an unreachable or refused one is skipped and counted, and a
   face with fewer than `min_views_per_face` left is refused before anything moves;
3. every move (view to view, and home) is planned and checked before it runs, as the cycle's are
   (cell.cycle.CellRunner's planner, checker and execution, which this class inherits); a move
   the checks refuse skips its view;
4. each view's mask is the segmenter's component at the part's point (cell.second_look.match_part,
   within `match_tol_m`); a view is refused, with the reason, when no component lies there, when
   the mask touches the image border (part cut off), or when its metric area (pixels x z^2 / (fx
   fy)) is more than `area_ratio` away from the median of the face's other views;
5. the operator turns the part onto its next stable face (Enter, or `s` to skip; the simulated
   operator flips it: `SimOperator`) and steps 1-4 run again, up to `max_faces`;
6. the class is enrolled from the accepted views (support pool, with each view also under two
   other lamps, and the live size profile of the views, through the inventory's own backbone and
   head: the other classes' banks are not rewritten), and its
   separability against the enrolled classes of its coarse category is reported
   (`separability_report`).

Every capture is written at once in the benchmark layout (`TeachCaptures`: rgb/, 16-bit depth/,
intrinsics.json, annotations.json with the accepted views' COCO masks; each image carries the
flange pose it was taken from; the home view of each face in home/), so a stopped run keeps what it took and `caliper-cell enroll
--images` re-enrolls the class offline. The inventory changes only in step 6: a refusal, a fault
or Ctrl-C (the arm stops) leaves it as it was. `contact_sheet` draws every view with its mask.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol, Sequence

import cv2
import numpy as np

from cell.backproject import part_point_in_base
from cell.capture import LayoutFolder, close_devices
from cell.config import CellConfig
from cell.cycle import CellDevices, CellFault, CellRunner
from cell.second_look import match_part, touches_border
from motion.arm import ArmError
from motion.errors import PlanRejected
from motion.kinematics import Unreachable
from motion.transforms import inv_T, make_T
from motion.trajectory import PoseGoal
from perception.benchmark import layout as L
from perception.benchmark.metrics import separability
from perception.errors import InventoryError, PerceptionError
from perception.frames import CameraError, CameraTimeout, Detection, RGBDFrame
from perception.preprocess import photometric_jitter
from perception.recognizer import Recognizer

D455_MIN_Z_M = 0.52            # the D455's Min-Z at 1280 x 720 (sim/d455.py): no depth nearer
PART_HEIGHT_SPARE_M = 0.03     # the tallest part's top stands this much nearer than its centre
# Separability warning: a new class is "indistinguishable" from an existing one when both its
# appearance separability S(new -> other) (mean / std of the leave-one-out margin over the new
# support views, perception.benchmark.metrics.separability) is below APPEARANCE_S_MIN (the margin
# is positive by less than half its spread: about a third of its own views lie nearer the other
# class) and its size profile lies within SIZE_Z_MIN combined sigmas of the other's on both
# log-extents (the two size distributions overlap over most of their mass). The shipped
# screw_h / screw_i pair (one look, 1.4x in size) reads S = 0.1 and 3.9 sigma: told apart by size.
APPEARANCE_S_MIN = 0.5
SIZE_Z_MIN = 1.0


class TeachRefused(RuntimeError):
    """The routine refused the part (no part, several, too few views, a name that exists...);
    the message says why and what to do. Nothing was enrolled."""


@dataclass(frozen=True)
class TeachParams:
    """The view set and the mask gates (see the module docstring); lamp_copies: each accepted view
    also joins the support pool under that many other lamps (perception.preprocess.
    photometric_jitter, drawn from `seed`), not the size profile. Angles in degrees, m."""

    azimuths: int = 8
    elevations_deg: tuple[float, ...] = (80.0, 65.0, 50.0)
    distance_m: float = 0.60
    max_faces: int = 3
    min_views_per_face: int = 6
    min_views: int = 8
    match_tol_m: float = 0.025
    area_ratio: float = 2.0
    lamp_copies: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        if self.distance_m < D455_MIN_Z_M + PART_HEIGHT_SPARE_M:
            raise ValueError(f"view distance {self.distance_m * 1000:.0f} mm is inside the D455's depth blind zone: "
                             f"give at least {(D455_MIN_Z_M + PART_HEIGHT_SPARE_M) * 1000:.0f} mm (Min-Z "
                             f"{D455_MIN_Z_M * 1000:.0f} mm + the part's height)")
        if self.azimuths < 1 or not self.elevations_deg or self.max_faces < 1:
            raise ValueError("the view set needs at least one azimuth, one elevation and one face")
        if any(not 10.0 <= e <= 90.0 for e in self.elevations_deg):
            raise ValueError(f"elevations must lie in 10-90 deg above the table, got {self.elevations_deg}")


@dataclass(frozen=True)
class View:
    """One planned view: where the camera looks from (T_base_cam) and the TCP pose that puts it
    there (T_base_tcp), both base frame, m; azimuth about the part (deg, from base +x) and
    elevation above the table (deg)."""

    face: int
    index: int
    azimuth_deg: float
    elevation_deg: float
    T_base_cam: np.ndarray
    T_base_tcp: np.ndarray


def view_poses(p_base: np.ndarray, params: TeachParams, T_base_cam_ref: np.ndarray, T_flange_cam: np.ndarray,
               T_flange_tcp: np.ndarray, face: int = 0) -> list[View]:
    """The view set around p_base (3,) base m: for each elevation (highest first) every azimuth,
    alternating the direction of travel so consecutive views stay close. The camera looks at
    p_base from `params.distance_m`; its image x axis is T_base_cam_ref's x (home's) made
    perpendicular to the optical axis."""
    p = np.asarray(p_base, dtype=float).reshape(3)
    ref_x = np.asarray(T_base_cam_ref, dtype=float)[:3, 0]
    views = []
    for e, elevation in enumerate(params.elevations_deg):
        azimuths = [360.0 * k / params.azimuths for k in range(params.azimuths)]
        if e % 2:
            azimuths.reverse()
        for azimuth in azimuths:
            el, az = np.deg2rad(elevation), np.deg2rad(azimuth)
            towards_cam = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            z = -towards_cam
            x = ref_x - (ref_x @ z) * z
            if np.linalg.norm(x) < 1e-6:            # home's x along the optical axis: any roll
                x = np.cross(z, [0.0, 0.0, 1.0])
            x /= np.linalg.norm(x)
            T_base_cam = make_T(np.column_stack([x, np.cross(z, x), z]), p + params.distance_m * towards_cam)
            views.append(View(face, len(views), float(azimuth), float(elevation), T_base_cam,
                              T_base_cam @ inv_T(T_flange_cam) @ T_flange_tcp))
    return views


def metric_area_m2(frame: RGBDFrame, mask: np.ndarray) -> float | None:
    """Area (m^2) the mask covers on a surface facing the camera: pixels x z^2 / (fx fy), z the
    median valid depth under the mask; None without valid depth."""
    z = frame.depth[mask]
    z = z[z > 0]
    if z.size == 0:
        return None
    K = frame.intrinsics
    return float(np.count_nonzero(mask) * np.median(z) ** 2 / (K.fx * K.fy))


def area_outliers(areas_m2: Sequence[float], max_ratio: float) -> list[tuple[int, float]]:
    """(index, ratio) of every area more than max_ratio times above or below the median of the
    others (m^2); none with fewer than 3 areas (no majority to compare with)."""
    a = np.asarray(areas_m2, dtype=float)
    if len(a) < 3:
        return []
    out = []
    for k in range(len(a)):
        ratio = float(a[k] / np.median(np.delete(a, k)))
        if not 1.0 / max_ratio <= ratio <= max_ratio:
            out.append((k, ratio))
    return out


@dataclass
class Capture:
    """One view as taken: its frame, the flange pose the robot reported (base, m), the part's
    proposed mask (None: no component at the part's point) and whether it was accepted."""

    view: View
    frame: RGBDFrame
    T_base_flange: np.ndarray
    mask: np.ndarray | None
    accepted: bool
    reason: str = ""
    area_m2: float | None = None
    stem: str = ""


class Operator(Protocol):
    """Who turns the part between faces."""

    def turn_part(self, face: int) -> bool:
        """Ask for the part to be put on its stable face number `face` (from 1); False: skip (no
        more faces). Called with the arm at home."""
        ...


class TerminalOperator:
    """A person at the terminal: Enter once the part lies on another face, `s` to skip. Without
    a terminal only the first face is taught."""

    def __init__(self, ask: Callable[[str], str] | None = None, log: Callable[[str], None] = print) -> None:
        self.ask, self.log = ask, log

    def turn_part(self, face: int) -> bool:
        import sys

        ask = self.ask
        if ask is None:
            if not sys.stdin or not sys.stdin.isatty():
                self.log("no terminal to ask for the part to be turned over: teaching one face only")
                return False
            ask = input
        answer = ask(f"Turn the part onto another stable face (face {face + 1}: e.g. the other side up), in the "
                     "same place under the camera.\n[Enter = continue, s = skip] ").strip().lower()
        return answer not in ("s", "skip")


class TeachCaptures:
    """The views of one teach run, written as they come (cell.capture.LayoutFolder: the benchmark
    layout), one category (the taught class). Every image record carries its view (face,
    azimuth, elevation), the flange pose T_base_flange (4x4, base frame, m) and joints it was taken
    at, whether it was accepted and why not; only accepted views have an annotation, so
    `enroll --images DIR` enrolls exactly them."""

    def __init__(self, folder: Path, name: str, coarse: str) -> None:
        category = [{"id": 1, "name": name, "supercategory": coarse, "role": "probe"}]
        self.folder = LayoutFolder(folder, category)
        self.home = LayoutFolder(Path(folder) / "home", category)
        self.dir, self.name = self.folder.dir, name
        self._ids: dict[int, int] = {}           # id(capture) -> image id

    def add_home(self, face: int, frame: RGBDFrame, T_base_flange: np.ndarray, mask: np.ndarray) -> None:
        """The part as the home view saw it on `face` (home/: its own layout folder, not in the
        support pool: `caliper-cell onboard --live` calibrates fusion on these)."""
        image_id = self.home.add_image(self.home.next_stem(f"home_f{face}_"), frame, T_base_flange, face=face)
        self.home.annotate(image_id, self.name, mask, face=face)
        self.home.flush()

    def add(self, c: Capture) -> None:
        """Write c's rgb and depth and rewrite annotations.json (atomically)."""
        c.stem = self.folder.next_stem(f"f{c.view.face}_v{c.view.index:02d}_")
        image_id = self.folder.add_image(c.stem, c.frame, c.T_base_flange, face=c.view.face, view=c.view.index,
                                         azimuth_deg=c.view.azimuth_deg, elevation_deg=c.view.elevation_deg,
                                         accepted=c.accepted, refused_because=c.reason or None)
        self._ids[id(c)] = image_id
        if c.accepted:
            self.folder.annotate(image_id, self.name, c.mask, face=c.view.face)
        self.folder.flush()

    def refuse(self, c: Capture, reason: str) -> None:
        """Mark an accepted capture refused after the fact (the face's size gate) and drop its mask."""
        c.accepted, c.reason = False, reason
        image_id = self._ids[id(c)]
        self.folder.image(image_id).update(accepted=False, refused_because=reason)
        self.folder.drop_annotations(image_id)
        self.folder.flush()


def contact_sheet(captures: Sequence[Capture], path: Path, columns: int = 6, thumb_px: int = 240) -> Path:
    """A PNG grid of every view: a square crop around the part (4x its mask's size, at least 160
    px; the image centre where no mask was found), the mask tinted (green: accepted, red:
    refused) and a label (face, azimuth, elevation, and why a view was refused). Returns the path."""
    if not captures:
        raise ValueError("no views to draw")
    rows = -(-len(captures) // columns)
    label_h = 22
    sheet = np.full((rows * (thumb_px + label_h), columns * thumb_px, 3), 255, np.uint8)
    for k, c in enumerate(captures):
        img = c.frame.rgb.astype(np.float32)
        h, w = img.shape[:2]
        cx, cy, side = w / 2, h / 2, 160.0
        if c.mask is not None and c.mask.any():
            tint = np.array((0, 200, 0) if c.accepted else (220, 0, 0), np.float32)
            img[c.mask] = 0.45 * img[c.mask] + 0.55 * tint
            x0, y0, bw, bh = L.mask_bbox(c.mask)
            cx, cy, side = x0 + bw / 2, y0 + bh / 2, max(side, 4.0 * max(bw, bh))
        side = min(side, h, w)
        x0 = int(np.clip(cx - side / 2, 0, w - side))
        y0 = int(np.clip(cy - side / 2, 0, h - side))
        crop = img[y0:y0 + int(side), x0:x0 + int(side)].astype(np.uint8)
        r, col = divmod(k, columns)
        y, x = r * (thumb_px + label_h), col * thumb_px
        sheet[y:y + thumb_px, x:x + thumb_px] = cv2.resize(crop, (thumb_px, thumb_px), interpolation=cv2.INTER_AREA)
        label = (f"f{c.view.face} az{c.view.azimuth_deg:.0f} el{c.view.elevation_deg:.0f} "
                 + ("ok" if c.accepted else f"NO: {c.reason}"))[:40]
        cv2.putText(sheet, label, (x + 3, y + thumb_px + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 110, 0) if c.accepted else (200, 0, 0), 1, cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write the contact sheet {path}")
    return path


def separability_report(recognizer: Recognizer, name: str) -> dict:
    """How the enrolled class `name` stands against the other classes of its coarse category:
    per class the appearance separability S(name -> other) over name's support views (not their
    lamp copies) and the
    size distance (largest over the two log-extents of |mu difference| / combined sigma); the
    closest class by each, and `indistinguishable`: the classes below both APPEARANCE_S_MIN and
    SIZE_Z_MIN (None for a class without a size profile counts as no size evidence: close)."""
    inv = recognizer.inventory
    coarse = inv.coarse_of(name)
    bank = inv.bank(name)
    # the views themselves: a view's lamp copies are near-duplicates of it, not other views
    own_bank = bank.embeddings[~np.char.endswith(bank.sources.astype(str), "-lamp")]
    sim = own_bank @ own_bank.T
    np.fill_diagonal(sim, -np.inf)
    own = sim.max(axis=1) if len(own_bank) > 1 else np.ones(len(own_bank))
    profile = inv.size_profile(name)
    rows = []
    for other in inv.class_names:
        if other == name or inv.coarse_of(other) != coarse:
            continue
        s = separability(own, (own_bank @ inv.bank(other).embeddings.T).max(axis=1))
        p = inv.size_profile(other)
        size_z = None
        if profile is not None and p is not None:
            size_z = float(max(abs(profile.mu_a - p.mu_a) / np.hypot(profile.sigma_a, p.sigma_a),
                               abs(profile.mu_b - p.mu_b) / np.hypot(profile.sigma_b, p.sigma_b)))
        rows.append({"class": other, "appearance_s": s, "size_z": size_z})
    if not rows:
        return {"coarse": coarse, "classes": [], "closest_appearance": None, "closest_size": None,
                "indistinguishable": []}
    sized = [r for r in rows if r["size_z"] is not None]
    return {
        "coarse": coarse, "classes": rows,
        "closest_appearance": min(rows, key=lambda r: r["appearance_s"]),
        "closest_size": min(sized, key=lambda r: r["size_z"]) if sized else None,
        "indistinguishable": [r["class"] for r in rows if r["appearance_s"] < APPEARANCE_S_MIN
                              and (r["size_z"] is None or r["size_z"] < SIZE_Z_MIN)],
    }


def separability_lines(rep: dict, name: str) -> list[str]:
    """The separability report in words (the lines `teach` prints)."""
    if not rep["classes"]:
        return [f"separability: {name} is the only {rep['coarse']} in the inventory"]
    a, s = rep["closest_appearance"], rep["closest_size"]
    lines = [f"separability of {name} among the {len(rep['classes'])} other {rep['coarse']}s: closest by appearance "
             f"{a['class']} (S = {a['appearance_s']:.2f}), closest by size "
             + ("none (no size profiles)" if s is None else f"{s['class']} ({s['size_z']:.1f} sigma)")]
    for other in rep["indistinguishable"]:
        lines.append(f"WARNING: {name} is indistinguishable from {other} by both appearance (S < {APPEARANCE_S_MIN}) "
                     f"and size (< {SIZE_Z_MIN} sigma): the cell will confuse them; teach more views, or check that "
                     "they really are different parts")
    return lines


@dataclass
class TeachResult:
    """What a teach run did. status: "enrolled", "refused", "interrupted" (Ctrl-C) or "fault";
    views_planned / views_skipped (unreachable or refused by the checks, with reasons) / captures
    (taken), accepted views, faces taught; the enrollment's support count and reliable sizes and
    the separability report when enrolled; the arm driver's class; wall_s the routine's wall time (s)."""

    name: str
    status: str
    reason: str = ""
    faces: int = 0
    views_planned: int = 0
    views_skipped: list = field(default_factory=list)
    captures: list = field(default_factory=list)
    n_support: int = 0
    n_reliable: int = 0
    separability: dict | None = None
    captures_dir: str = ""
    contact_sheet: str | None = None
    arm: str = ""
    wall_s: float = 0.0

    @property
    def accepted(self) -> int:
        return sum(c.accepted for c in self.captures)

    def to_dict(self) -> dict:
        return {"name": self.name, "status": self.status, "reason": self.reason, "faces": self.faces,
                "views_planned": self.views_planned, "views_skipped": len(self.views_skipped),
                "skipped": self.views_skipped, "views_captured": len(self.captures), "views_accepted": self.accepted,
                "refused_views": [{"face": c.view.face, "view": c.view.index, "why": c.reason}
                                  for c in self.captures if not c.accepted],
                "n_support": self.n_support, "n_reliable_sizes": self.n_reliable, "separability": self.separability,
                "captures_dir": self.captures_dir, "contact_sheet": self.contact_sheet, "arm": self.arm,
                "wall_s": self.wall_s}


class TeachRoutine(CellRunner):
    """The teach routine on a cell's devices (see the module docstring). It inherits the cycle's
    planner, checker use, execution, frame grabbing (after rest, with retries) and stopping, so
    every move and capture here is made as the cycle makes them."""

    def __init__(self, devices: CellDevices, config: CellConfig, name: str, coarse: str, captures_dir: Path,
                 params: TeachParams = TeachParams(), operator: Operator | None = None, replace: bool = False,
                 log: Callable[[str], None] = print, on_view: Callable[[Capture], None] | None = None) -> None:
        """`on_view(capture)` is called after each view is taken and written (progress)."""
        self.captures_store = TeachCaptures(captures_dir, name, coarse)
        # no recorder: the routine writes no cycle records, only its captures and teach.json
        super().__init__(devices, config, None, max_cycles=1, log=log)  # type: ignore[arg-type]
        self.name, self.coarse, self.params = name, coarse, params
        self.operator = operator if operator is not None else TerminalOperator(log=log)
        self.replace = replace
        self.on_view = on_view
        self.result = TeachResult(name, "refused", captures_dir=str(self.captures_store.dir),
                                  arm=type(devices.arm).__name__)

    # ------------------------------------------------------------------ the routine
    def run(self) -> TeachResult:  # type: ignore[override]  # the cycle's run() returns a summary dict
        """Teach the part; returns the result (also written as teach.json beside the captures)."""
        t0 = time.perf_counter()
        r = self.result
        try:
            self._check_name()
            self._init()
            self._home()
            while True:
                self._teach_face(r.faces)
                r.faces += 1
                self._home()
                if r.faces >= self.params.max_faces or not self.operator.turn_part(r.faces):
                    break
            if r.accepted < self.params.min_views:
                raise TeachRefused(f"only {r.accepted} views of {self.name} were usable (need {self.params.min_views}); "
                                   f"{len(r.views_skipped)} views were unreachable and "
                                   f"{len(r.captures) - r.accepted} masks refused: put the part nearer the middle "
                                   "of the table, or ask for more views (--azimuths)")
            self._enroll()
            r.status = "enrolled"
        except TeachRefused as err:
            r.status, r.reason = "refused", str(err)
        except KeyboardInterrupt:
            r.status, r.reason = "interrupted", "operator stop (Ctrl-C): the arm was stopped, the inventory is unchanged"
            self._safe_stop()
        except (ArmError, CameraTimeout, CameraError, CellFault, PerceptionError, PlanRejected, Unreachable) as err:
            r.status, r.reason = "fault", f"{type(err).__name__}: {err}; the inventory is unchanged"
            self._safe_stop()
        finally:
            close_devices(self.dev, self.log)
            if r.captures:
                r.contact_sheet = str(contact_sheet(r.captures, self.captures_store.dir / "contact_sheet.png"))
            r.wall_s = time.perf_counter() - t0
            L.write_json(self.captures_store.dir / "teach.json", r.to_dict())
        return r

    def _check_name(self) -> None:
        names = self.dev.recognizer.class_names
        if self.name in names and not self.replace:
            raise TeachRefused(f"class {self.name!r} is already in the inventory; pass --replace to teach it again "
                               "(its bank is replaced), or choose another --name")

    def _find_part(self, face: int) -> tuple[np.ndarray, RGBDFrame, np.ndarray]:
        """From home: (p_base, the frame, T_base_flange) of the one part on the table (the frame
        and the part's mask are saved in the captures' home/ folder)."""
        frame = self._grab()
        T_base_flange = self.dev.arm.flange_pose()
        dets = self._segment(frame)
        if len(dets) != 1:
            seen = "no part" if not dets else f"{len(dets)} parts"
            raise TeachRefused(f"the camera sees {seen} from home; put exactly one part on the empty table, where the "
                               "camera sees it from home, and run again")
        try:
            p_base = part_point_in_base(frame, dets[0].mask, T_base_flange, self.dev.T_flange_cam)
        except PerceptionError as err:
            raise TeachRefused(f"the part seen from home has no valid depth ({err}); check the camera's depth") from err
        self.captures_store.add_home(face, frame, T_base_flange, dets[0].mask)
        self.log(f"part found at ({p_base[0] * 1000:.0f}, {p_base[1] * 1000:.0f}, {p_base[2] * 1000:.0f}) mm (base)")
        return p_base, frame, T_base_flange

    def _segment(self, frame: RGBDFrame) -> list[Detection]:
        segmenter = self.dev.recognizer.segmenter
        if segmenter is None:
            raise InventoryError("the inventory's recognizer has no segmenter; teaching needs one to mask the views")
        return segmenter.segment(frame)

    def _reachable(self, views: list[View]) -> list[tuple[View, np.ndarray]]:
        """The views the arm can take (IK from home, then the resting-pose checks), with their joints;
        the others are recorded as skipped with the reason."""
        out = []
        for v in views:
            try:
                q = self.dev.model.ik_tcp(v.T_base_tcp, self.cfg.home_q)
                self.dev.checker.check_configuration(q)
            except (Unreachable, PlanRejected) as err:
                self.result.views_skipped.append({"face": v.face, "view": v.index, "azimuth_deg": v.azimuth_deg,
                                                  "elevation_deg": v.elevation_deg,
                                                  "why": f"{type(err).__name__}: {err}"})
                continue
            out.append((v, q))
        return out

    def _teach_face(self, face: int) -> None:
        r, prm = self.result, self.params
        p_base, _, T_home_flange = self._find_part(face)
        views = view_poses(p_base, prm, T_home_flange @ self.dev.T_flange_cam, self.dev.T_flange_cam,
                           self.dev.model.tcp, face)
        r.views_planned += len(views)
        reachable = self._reachable(views)
        skipped_here = len(views) - len(reachable)
        self.log(f"face {face}: {len(views)} views planned, {skipped_here} unreachable or refused by the checks")
        if len(views) < prm.min_views_per_face:
            raise TeachRefused(f"the view set has only {len(views)} views per face (need {prm.min_views_per_face}): "
                               "ask for more --azimuths or --elevations")
        if len(reachable) < prm.min_views_per_face:
            raise TeachRefused(f"the arm can reach only {len(reachable)} of the {len(views)} views around the part on "
                               f"face {face} (need {prm.min_views_per_face}): put the part nearer the middle of the table, or "
                               "ask for views the arm can take there (steeper --elevations, more --azimuths)")
        taken: list[Capture] = []
        for view, _q in reachable:
            try:
                plan = self.planner.plan(self.dev.arm.q(), [PoseGoal(view.T_base_tcp, f"view {view.index}")],
                                         self.cfg.speed_fraction)
                self.dev.checker.check(plan)
            except (PlanRejected, Unreachable, ValueError) as err:
                r.views_skipped.append({"face": face, "view": view.index, "azimuth_deg": view.azimuth_deg,
                                        "elevation_deg": view.elevation_deg, "why": f"move refused: {err}"})
                continue
            self._execute(plan)
            frame = self._grab()
            capture = self._judge_view(view, frame, self.dev.arm.flange_pose(), p_base)
            self.captures_store.add(capture)
            r.captures.append(capture)
            taken.append(capture)
            if not capture.accepted:
                self.log(f"view {view.index} (az {view.azimuth_deg:.0f}, el {view.elevation_deg:.0f}) refused: "
                         f"{capture.reason}")
            if self.on_view is not None:
                self.on_view(capture)
        self._size_gate(taken)

    def _judge_view(self, view: View, frame: RGBDFrame, T_base_flange: np.ndarray, p_base: np.ndarray) -> Capture:
        """The view's mask (the component at the part's point) and whether it is plausible."""
        dets = self._segment(frame)
        T_base_cam = T_base_flange @ self.dev.T_flange_cam
        k, dist = match_part(p_base, frame, dets, T_base_cam, self.params.match_tol_m)
        if k is None:
            nearest = "" if dist is None else f" (nearest {dist * 1000:.0f} mm)"
            return Capture(view, frame, T_base_flange, None, False,
                           f"no part within {self.params.match_tol_m * 1000:.0f} mm of the part's position{nearest}")
        mask = dets[k].mask
        area = metric_area_m2(frame, mask)
        if touches_border(mask):
            return Capture(view, frame, T_base_flange, mask, False, "mask touches the image border", area)
        if area is None:
            return Capture(view, frame, T_base_flange, mask, False, "no valid depth under the mask")
        return Capture(view, frame, T_base_flange, mask, True, "", area)

    def _size_gate(self, taken: list[Capture]) -> None:
        """Refuse the face's accepted views whose metric area is implausible (`area_outliers`)."""
        ok = [c for c in taken if c.accepted]
        for k, ratio in area_outliers([c.area_m2 for c in ok], self.params.area_ratio):
            self.captures_store.refuse(ok[k], f"mask area {ratio:.2f} x the other views' median")
            self.log(f"view {ok[k].view.index} refused: mask area {ratio:.2f} x the other views' median")

    def _enroll(self) -> None:
        """Enroll the accepted views (perception.enroll_class through the recognizer). With
        --replace the new class is enrolled under a temporary name first (the slow part: embedding
        and measuring), then swapped in by manifest writes only, so a stop midway leaves the old
        class or the new one, never neither."""
        r = self.result
        ok = [c for c in r.captures if c.accepted]
        rec = self.dev.recognizer
        frames, masks = [c.frame for c in ok], [c.mask for c in ok]
        # each view under other lamps too (the benchmark onboarding's photometric copies): one
        # lamp at teaching must not leave the class unrecognisable when the cell's light changes
        rng = np.random.default_rng([self.params.seed, 15])
        lamps = [(photometric_jitter(f.rgb, rng), m) for f, m in zip(frames, masks)
                 for _ in range(self.params.lamp_copies)]
        provenance = {"captures": r.captures_dir, "faces": r.faces, "views": len(ok),
                      "lamp_copies": self.params.lamp_copies}
        replacing = self.replace and self.name in rec.class_names
        target = f"{self.name}.teach-new" if replacing else self.name
        try:
            report = rec.enroll(target, self.coarse, frames, masks, source="teach", provenance=provenance,
                                appearance_only=lamps)
        except InventoryError as err:
            raise TeachRefused(f"{self.name} could not be enrolled: {err}") from err
        if replacing:
            inv = rec.inventory
            bank, profile = inv.bank(target), inv.size_profile(target)
            rec.remove(self.name)
            inv.add_class(self.name, self.coarse, bank, profile, dict(provenance, source="teach", replaced=True))
            rec.remove(target)
        r.n_support, r.n_reliable = report.n_support, report.n_reliable
        r.separability = separability_report(rec, self.name)


class SimOperator:
    """The simulated operator: turns part `index` of the scene onto its next stable pose
    (sim.parts.stable_poses, in their order), where it lay, at a yaw drawn from `rng`, and lets it
    settle; says no once every stable pose has been shown."""

    def __init__(self, world, index: int, cls: str, rng: np.random.Generator, log: Callable[[str], None] = print):
        from sim.parts import get_part, stable_poses

        self.world, self.index, self.rng, self.log = world, index, rng, log
        self.poses = stable_poses(get_part(cls))

    def turn_part(self, face: int) -> bool:
        from sim.scenes import DROP_CLEARANCE_M, settle

        if face >= len(self.poses):
            return False
        pose = self.poses[face]
        T = pose.T_table_part(float(self.rng.uniform(0.0, 2 * np.pi)))
        T[:2, 3] = self.world.part_pose(self.index)[:2, 3]
        T[2, 3] += DROP_CLEARANCE_M
        self.world.set_part_pose(self.index, T)
        settle(self.world)
        self.log(f"simulated operator: part turned onto face {face} ({pose.label})")
        return True
