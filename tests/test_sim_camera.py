"""The simulated D455: intrinsics conventions, back-projection, and the depth-noise model."""
import numpy as np
import pytest

from motion.transforms import inv_T, transform_points
from perception.frames import CameraTimeout
from sim.d455 import DepthNoiseModel, d455_intrinsics
from sim.layout import HOME_Q
from sim.sim_camera import SimCamera
from sim.world import WorldSpec, build_world

MARKERS_XY = [(-0.12, -0.40), (0.0, -0.45), (0.15, -0.52), (0.08, -0.36)]


def _marker_world(resolution):
    bodies = "\n".join(
        f'<geom name="marker{k}" type="box" pos="{x} {y} 0.0005" size="0.012 0.012 0.0005" '
        f'rgba="0.9 0.05 0.05 1" contype="0" conaffinity="0"/>' for k, (x, y) in enumerate(MARKERS_XY))
    world = build_world(WorldSpec(resolution=resolution, extra_bodies=bodies))
    world.set_arm_q(HOME_Q)
    return world


def test_intrinsics_are_the_d455_colour_mode():
    k = d455_intrinsics(1280, 720)
    assert k.fx == k.fy == 640.0
    hfov = 2 * np.degrees(np.arctan(640 / k.fx))
    vfov = 2 * np.degrees(np.arctan(360 / k.fy))
    assert hfov == pytest.approx(90.0)
    assert vfov == pytest.approx(58.7, abs=0.1)
    small = d455_intrinsics(640, 360)
    assert small.fx == 320.0 and small.cx == pytest.approx((k.cx + 0.5) / 2 - 0.5)


@pytest.mark.parametrize("size", [(0, 720), (1280, 0), (-5, 10)])
def test_zero_resolution_is_refused(size):
    with pytest.raises(ValueError, match="positive"):
        d455_intrinsics(*size)


def test_non_16_9_resolution_is_refused():
    with pytest.raises(ValueError, match="16:9"):
        d455_intrinsics(640, 480)


def test_compiled_camera_matches_requested_intrinsics():
    world = _marker_world((640, 360))
    built, compiled = world.camera_intrinsics(), world.compiled_intrinsics()
    assert built.matches(compiled, tol_px=1e-3)


@pytest.mark.parametrize("resolution", [(640, 360), (1280, 720)])
def test_back_projection_recovers_table_points(resolution):
    """Marker centres back-projected through depth + intrinsics + camera pose land within 2 mm."""
    world = _marker_world(resolution)
    rgb, depth, _ = world.render()
    intr = world.camera_intrinsics()
    T_world_cam = world.camera_pose()
    red = (rgb[..., 0] > 150) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60)
    import cv2

    n, labels = cv2.connectedComponents(red.astype(np.uint8))
    found = []
    for lab in range(1, n):
        v, u = np.nonzero(labels == lab)
        z = depth[v, u]
        pts_cam = np.column_stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z])
        found.append(transform_points(T_world_cam, pts_cam).mean(axis=0))
    assert len(found) == len(MARKERS_XY)
    for x, y in MARKERS_XY:
        truth = np.array([x, y, 0.001])
        err = min(np.linalg.norm(f - truth) for f in found)
        assert err <= 0.002, f"marker at {truth} recovered with {err * 1000:.2f} mm error"
    # and the whole visible table top back-projects onto z = 0
    v, u = np.nonzero((depth > 0) & ~red)
    sel = np.random.default_rng(0).choice(len(v), 2000)
    z = depth[v[sel], u[sel]]
    pts = np.column_stack([(u[sel] - intr.cx) / intr.fx * z, (v[sel] - intr.cy) / intr.fy * z, z])
    table = transform_points(T_world_cam, pts)
    on_table = np.abs(table[:, 2]) < 0.01
    assert on_table.mean() > 0.95
    assert np.abs(table[on_table, 2]).max() < 0.002


def test_camera_looks_down_from_home():
    world = _marker_world((320, 180))
    T_world_cam = world.camera_pose()
    assert T_world_cam[2, 3] > 0.6                    # above the D455's minimum depth
    assert T_world_cam[:3, 2] @ np.array([0, 0, -1.0]) > 0.99
    T_cam_world = inv_T(T_world_cam)
    assert np.isclose(T_cam_world[:3, :3].T @ T_cam_world[:3, :3], np.eye(3)).all()


def test_noise_model_statistics():
    model = DepthNoiseModel()
    rng = np.random.default_rng(1)
    z = np.full((200, 320), 1.2, dtype=np.float32)
    rgb = np.full((200, 320, 3), 180, dtype=np.uint8)
    noisy, _ = model.apply(z, rgb, rng)
    valid = noisy > 0
    assert 0.99 < valid.mean() < 1.0                               # speckle dropouts only
    sigma = model.axial_sigma_m(1.2, 320)
    assert np.std(noisy[valid] - 1.2) == pytest.approx(np.sqrt(sigma**2 + 0.001**2 / 12), rel=0.15)
    assert np.allclose(np.round(noisy[valid] / 0.001) * 0.001, noisy[valid], atol=1e-6)   # 1 mm steps
    # too close for the D455: no depth
    near, _ = model.apply(np.full((10, 10), 0.3, np.float32), rgb[:10, :10], rng)
    assert not near.any()
    # dark surfaces drop out
    dark, _ = model.apply(z, np.zeros_like(rgb), rng)
    assert (dark > 0).mean() < 0.3


def test_occlusion_shadow_is_left_of_a_near_object():
    model = DepthNoiseModel()
    z = np.full((20, 200), 0.65, dtype=np.float64)
    z[:, 100:140] = 0.60                                      # a 5 cm tall object
    shadow = model.occlusion_shadow(z)
    f = model.depth_focal_px(200)
    width = f * model.baseline_m * (1 / 0.60 - 1 / 0.65)
    cols = np.nonzero(shadow[10])[0]
    assert cols.max() == 99 and len(cols) == pytest.approx(width, abs=1.0)
    assert not shadow[:, 100:].any()


def test_sim_camera_frame_and_stall():
    world = _marker_world((320, 180))
    cam = SimCamera(world, np.random.default_rng(0), stall_after=1)
    with pytest.raises(CameraTimeout, match="start"):
        cam.capture()
    cam.start()
    frame = cam.capture()
    assert frame.rgb.shape == (180, 320, 3) and frame.depth.dtype == np.float32
    np.testing.assert_allclose(frame.q, HOME_Q)
    assert frame.meta["instance_ids"].shape == (180, 320)
    with pytest.raises(CameraTimeout, match="no frame"):
        cam.capture()
