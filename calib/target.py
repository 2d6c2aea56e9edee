"""The ChArUco calibration target: its definition, detection, board pose and view quality.

Frame `target` is OpenCV's ChArUco board frame: origin at the outer corner of the first
square (top-left of the printed board), +x along the squares_x direction, +y along squares_y
(down the printed page), +z = x cross y, into the board (away from a camera that sees it).
A camera that faces the board squarely therefore has R_cam_target close to identity.

Unlike a plain chessboard, whose corner order can come back reversed (a 180 deg flip),
every ChArUco corner has an id, so the board pose is unambiguous.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from calib.errors import BoardConfigError
from motion.transforms import make_T
from perception.frames import Intrinsics

ARUCO_DICTIONARIES: dict[str, int] = {
    name: getattr(cv2.aruco, name) for name in dir(cv2.aruco) if name.startswith("DICT_")
}


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares_x x squares_y squares of square_m metres, markers of marker_m
    metres from the ArUco dictionary `dictionary` (e.g. "DICT_5X5_100"); `legacy` selects the
    pre-4.6 OpenCV pattern (boards printed by older tools, even squares_y). The default
    7 x 5 x 30 mm board prints on A4 with its scale bar."""

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.03
    marker_m: float = 0.022
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    def __post_init__(self) -> None:
        for name in ("squares_x", "squares_y"):
            value = getattr(self, name)
            if int(value) != value or int(value) < 3:
                raise BoardConfigError(f"{name} must be an integer >= 3, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name in ("square_m", "marker_m"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0):
                raise BoardConfigError(f"{name} must be a positive length in metres, got {value!r}")
            if value > 0.5:
                raise BoardConfigError(
                    f"{name} = {value} m is implausibly large for a calibration square; "
                    "was it given in millimetres? Pass metres (e.g. 0.04), or square_mm in a config file")
            object.__setattr__(self, name, value)
        if self.marker_m >= self.square_m:
            raise BoardConfigError(
                f"marker_m ({self.marker_m} m) must be smaller than square_m ({self.square_m} m); "
                "the marker sits inside a white square")
        if self.dictionary not in ARUCO_DICTIONARIES:
            known = ", ".join(sorted(n for n in ARUCO_DICTIONARIES if "_" in n[5:]))
            raise BoardConfigError(f"unknown ArUco dictionary {self.dictionary!r}; known: {known}")
        available = cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARIES[self.dictionary]).bytesList.shape[0]
        if self.n_markers > available:
            raise BoardConfigError(
                f"a {self.squares_x} x {self.squares_y} board needs {self.n_markers} markers but "
                f"{self.dictionary} has only {available}; choose a larger dictionary (e.g. DICT_5X5_250)")
        object.__setattr__(self, "legacy", bool(self.legacy))

    @property
    def n_markers(self) -> int:
        return (self.squares_x * self.squares_y) // 2

    @property
    def n_corners(self) -> int:
        """Number of inner (ChArUco) corners."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def size_m(self) -> tuple[float, float]:
        """(width along target x, height along target y) of the squares area, metres."""
        return (self.squares_x * self.square_m, self.squares_y * self.square_m)

    @property
    def centre_target(self) -> np.ndarray:
        """(3,) centre of the board in `target` (m)."""
        w, h = self.size_m
        return np.array([w / 2.0, h / 2.0, 0.0])

    def outline_target(self) -> np.ndarray:
        """(4, 3) outer corners of the squares area in `target` (m)."""
        w, h = self.size_m
        return np.array([[0.0, 0.0, 0.0], [w, 0.0, 0.0], [w, h, 0.0], [0.0, h, 0.0]])

    def corners_target(self) -> np.ndarray:
        """(n_corners, 3) ChArUco corners in `target` (m), row i is corner id i."""
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARIES[self.dictionary])
        board = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, dictionary)
        board.setLegacyPattern(self.legacy)
        return board

    def to_dict(self) -> dict:
        return {"squares_x": self.squares_x, "squares_y": self.squares_y, "square_m": self.square_m,
                "marker_m": self.marker_m, "dictionary": self.dictionary, "legacy": self.legacy}

    @classmethod
    def from_dict(cls, d: dict) -> "BoardSpec":
        """From a saved dict (metres) or a person-edited config table (`square_mm`, `marker_mm`)."""
        d = dict(d)
        for key in ("square", "marker"):
            if f"{key}_mm" in d:
                if f"{key}_m" in d:
                    raise BoardConfigError(f"give either {key}_mm or {key}_m for the board, not both")
                d[f"{key}_m"] = float(d.pop(f"{key}_mm")) / 1000.0
        known = {"squares_x", "squares_y", "square_m", "marker_m", "dictionary", "legacy"}
        unknown = set(d) - known
        if unknown:
            raise BoardConfigError(
                f"unknown board field(s) {sorted(unknown)}; expected squares_x, squares_y, "
                "square_mm (or square_m), marker_mm (or marker_m), dictionary, legacy")
        missing = {"squares_x", "squares_y", "square_m", "marker_m"} - set(d)
        if missing:
            raise BoardConfigError(f"board definition lacks {sorted(missing)}")
        return cls(**d)


@dataclass(frozen=True)
class ViewLimits:
    """When a board view is too weak to use.

    min_corners: fewest ChArUco corners; max_rms_px: largest RMS reprojection error of the
    board pose (px); min_sharpness: smallest `laplacian_sharpness` of the board's image region
    (1/px^2), below which the view is taken as motion-blurred.
    corner_outlier_sigmas / corner_outlier_min_px / max_corner_outlier_fraction: a corner whose
    residual under the board pose exceeds max(sigmas x the view's robust corner noise, min_px)
    is dropped and the pose refitted, worst first, at most that fraction of the corners
    (`reject_corner_outliers`); 0 sigmas turns it off.
    """

    min_corners: int = 8
    max_rms_px: float = 1.0
    min_sharpness: float = 0.09
    corner_outlier_sigmas: float = 3.5
    corner_outlier_min_px: float = 0.1
    max_corner_outlier_fraction: float = 0.3


@dataclass
class BoardView:
    """One detected (or rejected) board view.

    ids (N,) int corner ids; corners_px (N, 2) sub-pixel corners (u, v) in the distorted image;
    points_target (N, 3) matching board points (m); T_cam_target 4x4 board pose (None when no pose);
    rms_px RMS reprojection error of that pose; sharpness `laplacian_sharpness` of the board region;
    accepted/reason: `reason` is a code (`no_board`, `too_few_corners`, `collinear`,
    `pose_failed`, `high_reprojection_error`, `motion_blur`, and from calib.routine `arm_moving`,
    `invalid_flange_pose`)
    and `detail` a sentence;
    outlier_ids (M,) ids of detected corners dropped as outliers of the board pose (not in ids).
    """

    ids: np.ndarray
    corners_px: np.ndarray
    points_target: np.ndarray
    T_cam_target: np.ndarray | None
    rms_px: float
    sharpness: float
    accepted: bool
    reason: str | None = None
    detail: str = ""
    residuals_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    outlier_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))

    @property
    def n_corners(self) -> int:
        return int(len(self.ids))


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 grey image from an RGB (H, W, 3) or grey (H, W) uint8 image."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"board images must be uint8, got {image.dtype}")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    raise ValueError(f"board images must be H x W grey or H x W x 3 RGB, got shape {image.shape}")


def laplacian_sharpness(gray: np.ndarray, region_px: np.ndarray | None = None) -> float:
    """Contrast-free sharpness: variance of the Laplacian divided by the mean squared Sobel
    gradient, inside the convex hull of region_px (K, 2) px (whole image when None), in 1/px^2.

    For an edge blurred over w px the ratio falls like 1/w^2 whatever the print contrast or
    lighting, so one threshold serves every cell: rendered sharp boards give 0.18-0.23,
    5 px of motion blur 0.07-0.15, 9 px 0.04-0.11.
    """
    g = gray.astype(np.float64)
    lap = cv2.Laplacian(g, cv2.CV_64F, ksize=3)
    grad2 = cv2.Sobel(g, cv2.CV_64F, 1, 0, ksize=3) ** 2 + cv2.Sobel(g, cv2.CV_64F, 0, 1, ksize=3) ** 2
    if region_px is not None and len(region_px) >= 3:
        mask = np.zeros(gray.shape, np.uint8)
        hull = cv2.convexHull(np.round(region_px).astype(np.int32).reshape(-1, 1, 2))
        cv2.fillConvexPoly(mask, hull, 1)
        inside = mask.astype(bool)
        if inside.sum() > 16:
            lap, grad2 = lap[inside], grad2[inside]
    energy = float(np.mean(grad2))
    return float(np.var(lap) / energy) if energy > 0 else 0.0


def board_pose(points_target: np.ndarray, corners_px: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """T_cam_target (4x4) from >= 4 board points (N, 3) m and their pixels (N, 2): IPPE, then LM.

    Returns (T_cam_target, residuals_px (N, 2))."""
    obj = np.asarray(points_target, np.float64).reshape(-1, 1, 3)
    img = np.asarray(corners_px, np.float64).reshape(-1, 1, 2)
    dist = np.asarray(intrinsics.dist, np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, intrinsics.K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise cv2.error("solvePnP (IPPE) found no board pose")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, intrinsics.K, dist, rvec, tvec)
    projected, _ = cv2.projectPoints(obj, rvec, tvec, intrinsics.K, dist)
    residuals = projected.reshape(-1, 2) - img.reshape(-1, 2)
    return make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3)), residuals


# median of the norm of a 2-D isotropic Gaussian with per-axis sigma 1 (Rayleigh): sqrt(2 ln 2)
_RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))


def reject_corner_outliers(points_target: np.ndarray, corners_px: np.ndarray, intrinsics: Intrinsics, *,
                           sigmas: float = 3.5, min_px: float = 0.1, max_fraction: float = 0.3,
                           min_keep: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop corners that do not fit the board pose, worst first, refitting after each.

    The corner noise is estimated robustly from the view itself (median residual norm /
    sqrt(2 ln 2), per axis), so the test adapts to each camera; a corner is an outlier when its
    residual norm exceeds max(sigmas x noise, min_px). At most floor(max_fraction x N) corners
    go and at least min_keep stay. A shadow edge crossing a corner's window, or an occluder
    beside it, biases that corner by pixels while its neighbours stay within a tenth of one.

    points_target (N, 3) m, corners_px (N, 2) px. Returns (keep (N,) bool, T_cam_target 4x4 of
    the kept corners, residuals_px (K, 2) of the kept corners)."""
    points_target = np.asarray(points_target, np.float64)
    corners_px = np.asarray(corners_px, np.float64)
    keep = np.ones(len(corners_px), bool)
    T, residuals = board_pose(points_target, corners_px, intrinsics)
    budget = min(int(math.floor(max_fraction * len(keep))), len(keep) - min_keep)
    while sigmas > 0 and budget > 0:
        norms = np.linalg.norm(residuals, axis=1)
        limit = max(sigmas * float(np.median(norms)) / _RAYLEIGH_MEDIAN, min_px)
        worst = int(np.argmax(norms))
        if norms[worst] <= limit:
            break
        keep[np.nonzero(keep)[0][worst]] = False
        budget -= 1
        T, residuals = board_pose(points_target[keep], corners_px[keep], intrinsics)
    return keep, T, residuals


class BoardDetector:
    """Detects a ChArUco board in images of one camera and judges each view.

    `detect(image, intrinsics)` -> BoardView. image: uint8 RGB (H, W, 3) or grey (H, W).
    Sub-pixel corners come from CharucoDetector itself (local homography, then cornerSubPix
    with a window sized from the marker corners). A second fixed-window cornerSubPix pass was
    measured on rendered views and made blurred corners worse (0.04 -> 0.39 px RMS at 5 px
    motion blur), so there is none.
    """

    def __init__(self, spec: BoardSpec, limits: ViewLimits = ViewLimits()) -> None:
        self.spec = spec
        self.limits = limits
        self._board = spec.cv_board()
        self._detector = cv2.aruco.CharucoDetector(self._board)

    def _reject(self, reason: str, detail: str, ids=None, corners=None, points=None, sharpness=float("nan"),
                T=None, rms=float("nan"), residuals=None) -> BoardView:
        return BoardView(
            ids=np.zeros(0, int) if ids is None else ids,
            corners_px=np.zeros((0, 2)) if corners is None else corners,
            points_target=np.zeros((0, 3)) if points is None else points,
            T_cam_target=T, rms_px=rms, sharpness=sharpness, accepted=False, reason=reason, detail=detail,
            residuals_px=np.zeros((0, 2)) if residuals is None else residuals)

    def detect(self, image: np.ndarray, intrinsics: Intrinsics) -> BoardView:
        gray = to_gray(image)
        if gray.shape != intrinsics.shape:
            raise ValueError(
                f"image is {gray.shape[1]} x {gray.shape[0]} px but the intrinsics are for "
                f"{intrinsics.width} x {intrinsics.height}; pass the intrinsics of this stream")
        corners, ids, _, _ = self._detector.detectBoard(gray)
        if ids is None or corners is None or len(ids) == 0:
            return self._reject("no_board", "no ChArUco corner found; is the board in view and lit?",
                                sharpness=laplacian_sharpness(gray))
        ids = np.asarray(ids, int).reshape(-1)
        corners = np.asarray(corners, np.float64).reshape(-1, 2)
        sharpness = laplacian_sharpness(gray, corners)
        if len(ids) < self.limits.min_corners:
            return self._reject("too_few_corners",
                                f"{len(ids)} ChArUco corners found, need {self.limits.min_corners}; "
                                "bring the whole board into view", ids, corners, sharpness=sharpness)
        if self._board.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
            return self._reject("collinear", "the detected corners lie on one line; the pose is undetermined",
                                ids, corners, sharpness=sharpness)
        obj, img = self._board.matchImagePoints(corners.reshape(-1, 1, 2).astype(np.float32), ids.reshape(-1, 1))
        points = np.asarray(obj, np.float64).reshape(-1, 3)
        lim = self.limits
        try:
            keep, T, residuals = reject_corner_outliers(
                points, corners, intrinsics, sigmas=lim.corner_outlier_sigmas, min_px=lim.corner_outlier_min_px,
                max_fraction=lim.max_corner_outlier_fraction, min_keep=max(lim.min_corners, 4))
        except cv2.error as err:
            return self._reject("pose_failed", f"board pose failed: {err}", ids, corners, points, sharpness)
        outlier_ids = ids[~keep]
        ids, corners, points = ids[keep], corners[keep], points[keep]
        if not keep.all() and self._board.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
            return self._reject("collinear", "the corners left after dropping outliers lie on one line",
                                ids, corners, points, sharpness)
        rms = float(np.sqrt(np.mean(np.sum(residuals**2, axis=1))))
        if T[2, 3] <= 0 or not np.all(np.isfinite(T)):
            return self._reject("pose_failed", "board pose behind the camera or not finite",
                                ids, corners, points, sharpness, T, rms, residuals)
        if rms > self.limits.max_rms_px:
            return self._reject("high_reprojection_error",
                                f"board pose reprojects with {rms:.2f} px RMS (limit {self.limits.max_rms_px} px); "
                                "check the intrinsics, the board flatness and the board definition",
                                ids, corners, points, sharpness, T, rms, residuals)
        if sharpness < self.limits.min_sharpness:
            return self._reject("motion_blur",
                                f"board region sharpness {sharpness:.3f} below {self.limits.min_sharpness}; "
                                "the arm was moving or the image is out of focus: wait longer before capture",
                                ids, corners, points, sharpness, T, rms, residuals)
        return BoardView(ids=ids, corners_px=corners, points_target=points, T_cam_target=T, rms_px=rms,
                         sharpness=sharpness, accepted=True, residuals_px=residuals, outlier_ids=outlier_ids)


def detect_board(image: np.ndarray, spec: BoardSpec, intrinsics: Intrinsics,
                 limits: ViewLimits = ViewLimits()) -> BoardView:
    """One-shot `BoardDetector(spec, limits).detect(image, intrinsics)`."""
    return BoardDetector(spec, limits).detect(image, intrinsics)
