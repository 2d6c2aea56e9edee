"""Metric measurement (Sec. 4.4): back-projection, extents of known primitives, bad input."""
import numpy as np
import pytest

from perception.geometry import (MeasurementError, backproject_mask, backproject_pixels, mask_centroid,
                                 measure)
from perception.synth import SynthPart, default_intrinsics, look_down_pose, render_scene

K = default_intrinsics(1280, 720)


def _scene(parts, tilt=0.0, dist=0.4, noise=0.0, seed=0):
    return render_scene(K, look_down_pose(dist, tilt), parts, depth_noise_m=noise,
                        rng=np.random.default_rng(seed))


def test_backproject_pixels_hand_values():
    p = backproject_pixels(np.array([K.cx + K.fx]), np.array([K.cy - 2 * K.fy]), np.array([0.5]), K)
    np.testing.assert_allclose(p, [[0.5, -1.0, 0.5]])


def test_backproject_mask_lands_on_table_plane():
    frame, ids = _scene([], tilt=0.2)
    pts = backproject_mask(frame.depth, ids == 0, K)
    T_table_cam = look_down_pose(0.4, 0.2)
    z_table = pts @ T_table_cam[:3, :3].T[:, 2] + T_table_cam[2, 3]
    assert len(pts) == K.width * K.height
    np.testing.assert_allclose(z_table, 0.0, atol=1e-6)  # float32 depth


@pytest.mark.parametrize("tilt", [0.0, 0.3])
@pytest.mark.parametrize("yaw", [0.0, 0.4, np.pi / 4])
def test_rectangle_extents_within_one_percent(tilt, yaw):
    frame, ids = _scene([SynthPart("box", (0.08, 0.05, 0.001), yaw=yaw)], tilt=tilt)
    m = measure(frame.depth, ids == 1, K)
    assert m.reliable, m.reason
    assert m.major_m == pytest.approx(0.08, rel=0.01)
    assert m.minor_m == pytest.approx(0.05, rel=0.01)


def test_lying_cylinder_extents_and_centroid():
    frame, ids = _scene([SynthPart("cylinder", (0.06, 0.008), xy=(0.02, -0.01), yaw=1.0)])
    m = measure(frame.depth, ids == 1, K)
    assert m.major_m == pytest.approx(0.06, rel=0.03)
    assert m.minor_m == pytest.approx(0.016, rel=0.05)
    T_table_cam = look_down_pose(0.4)
    c_table = T_table_cam[:3, :3] @ m.centroid_cam + T_table_cam[:3, 3]
    np.testing.assert_allclose(c_table[:2], [0.02, -0.01], atol=1e-3)
    assert 0.008 < c_table[2] < 0.017  # visible upper surface of a 16 mm cylinder


def test_robust_to_flying_pixels_holes_and_noise():
    frame, ids = _scene([SynthPart("box", (0.08, 0.05, 0.02), yaw=0.3)], noise=0.001, seed=1)
    rng = np.random.default_rng(2)
    depth = frame.depth.copy()
    mask = ids == 1
    # dilate the mask onto the table (a sloppy segmenter), punch 20 % holes, add flying pixels on the rim
    import cv2
    sloppy = cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    holes = mask & (rng.random(mask.shape) < 0.2)
    depth[holes] = 0.0
    rim = sloppy & ~mask
    depth[rim] = depth[rim] - rng.uniform(0.0, 0.02, rim.sum())
    depth[mask & (rng.random(mask.shape) < 0.002)] = np.nan
    m = measure(depth, sloppy, K)
    clean = measure(frame.depth, mask, K)
    assert m.reliable
    assert m.major_m == pytest.approx(clean.major_m, rel=0.04)
    assert m.minor_m == pytest.approx(clean.minor_m, rel=0.06)


def test_bad_input_is_unreliable_with_reason_never_a_crash():
    frame, ids = _scene([SynthPart("box", (0.08, 0.05, 0.01))])
    mask = ids == 1
    zero = measure(np.zeros_like(frame.depth), mask, K)
    nan = measure(np.full_like(frame.depth, np.nan), mask, K)
    empty = measure(frame.depth, np.zeros_like(mask), K)
    tiny = np.zeros_like(mask)
    tiny[100:103, 100:103] = True
    small = measure(frame.depth, tiny, K)
    for m, word in ((zero, "no valid depth"), (nan, "no valid depth"), (empty, "empty mask"), (small, "erosion")):
        assert not m.reliable and m.major_m is None and m.extents_m is None
        assert word in m.reason
    sparse = mask & (np.random.default_rng(0).random(mask.shape) < 0.002)
    few = measure(frame.depth, mask & ~sparse, K)  # most of the mask valid -> fine
    assert few.reliable
    holey = frame.depth.copy()
    holey[mask & ~sparse] = 0.0  # only a handful of pixels keep depth
    m = measure(holey, mask, K)
    assert not m.reliable and "valid depth points" in m.reason


def test_mask_centroid_raises_typed_error_without_depth():
    frame, ids = _scene([SynthPart("box", (0.08, 0.05, 0.01))])
    c = mask_centroid(frame.depth, ids == 1, K)
    assert c[2] == pytest.approx(0.39, abs=1e-3)
    with pytest.raises(MeasurementError, match="no 3-D centroid"):
        mask_centroid(np.zeros_like(frame.depth), ids == 1, K)


def test_shape_mismatch_is_a_clear_error():
    frame, ids = _scene([])
    with pytest.raises(ValueError, match="mask shape"):
        measure(frame.depth, ids[:10] == 0, K)


def test_mask_centroid_is_not_dragged_by_depth_dropout_on_one_side():
    """A dark part loses depth on one side; the pointing centroid must stay on the part centre."""
    frame, ids = _scene([SynthPart("box", (0.08, 0.02, 0.01), yaw=0.3)], tilt=0.2)
    mask = ids == 1
    truth = backproject_mask(frame.depth, mask, K).mean(axis=0)
    v, u = np.nonzero(mask)
    holey = frame.depth.copy()
    left = u < np.quantile(u, 0.3)
    holey[v[left], u[left]] = 0.0                      # 30 % of the part without depth
    holey[v[::50], u[::50]] = 5.0                      # and a few flying pixels far behind it
    only_valid = backproject_mask(np.where(holey < 1.0, holey, 0.0), mask, K).mean(axis=0)
    assert np.linalg.norm(only_valid - truth) > 0.005  # what a valid-pixels-only mean would do
    assert np.linalg.norm(mask_centroid(holey, mask, K) - truth) < 0.0005
