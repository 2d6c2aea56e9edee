"""Crop preparation, identical for rendered and real views (Sec. 4.1 of the paper).

mask -> background normalisation (everything outside the mask set to a constant `fill`) ->
crop to the mask's bounding box -> square pad on the longest side (centred, `fill`) -> resize
to the backbone's input size. Images are uint8 RGB; masks bool H x W.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from perception.errors import PreprocessError


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Tight box (x0, y0, x1, y1) of a bool mask, x1/y1 exclusive; PreprocessError if empty."""
    m = np.asarray(mask, dtype=bool)
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    if rows.size == 0:
        raise PreprocessError("empty mask: nothing to crop; drop this detection or fix the segmenter's mask")
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def make_crop(rgb: np.ndarray, mask: np.ndarray, size: int, fill: Sequence[int] = (0, 0, 0),
              min_side_px: int = 2) -> np.ndarray:
    """size x size x 3 uint8 crop of the masked part (see module docstring).

    Raises PreprocessError for an empty mask, a crop whose box is narrower than `min_side_px`
    (a 1-pixel crop carries no appearance), or mismatched image/mask shapes."""
    img = np.asarray(rgb)
    m = np.asarray(mask)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise PreprocessError(f"rgb must be uint8 H x W x 3, got {img.dtype} {img.shape}")
    if m.shape != img.shape[:2]:
        raise PreprocessError(f"mask {m.shape} and image {img.shape[:2]} differ in size; pass the detection's full-frame mask")
    m = m.astype(bool, copy=False)
    x0, y0, x1, y1 = mask_box(m)
    w, h = x1 - x0, y1 - y0
    if min(w, h) < min_side_px:
        raise PreprocessError(f"mask box is {w} x {h} px, below {min_side_px} px on a side: too small to "
                              "recognise; move the camera closer or drop this detection")
    fill_arr = np.asarray(fill, dtype=np.uint8).reshape(1, 1, 3)
    crop = np.where(m[y0:y1, x0:x1, None], img[y0:y1, x0:x1], fill_arr)
    side = max(w, h)
    square = np.empty((side, side, 3), dtype=np.uint8)
    square[:] = fill_arr
    oy, ox = (side - h) // 2, (side - w) // 2
    square[oy:oy + h, ox:ox + w] = crop
    interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    return cv2.resize(square, (size, size), interpolation=interp)


def make_crops(rgb: np.ndarray, masks: Sequence[np.ndarray], size: int,
               fill: Sequence[int] = (0, 0, 0)) -> np.ndarray:
    """(N, size, size, 3) uint8 crops of each mask (N may be 0)."""
    out = np.empty((len(masks), size, size, 3), dtype=np.uint8)
    for i, m in enumerate(masks):
        out[i] = make_crop(rgb, m, size, fill)
    return out


def photometric_jitter(rgb: np.ndarray, rng: np.random.Generator, gain: tuple[float, float] = (0.6, 1.3),
                       tint: float = 0.08) -> np.ndarray:
    """uint8 H x W x 3 copy of `rgb` as under another lamp: brightness x U(gain) and colour
    temperature (red x (1 + t), blue x (1 - t), t ~ U(-tint, tint)), clipped to 0..255 as a
    sensor clips. Support views taken under one light then cover a cell whose light changes."""
    t = rng.uniform(-tint, tint)
    scale = rng.uniform(*gain) * np.array([1.0 + t, 1.0, 1.0 - t], np.float32)
    return np.clip(np.asarray(rgb, np.float32) * scale, 0, 255).astype(np.uint8)
