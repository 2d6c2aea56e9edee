"""Scenes by seed, the parts' metric truth as the camera sees it, the capture rigs, bad input."""
import numpy as np
import pytest

from motion.transforms import make_T, transform_points
from sim.d455 import d455_intrinsics
from sim.parts import footprint_extents, get_part, part_names, rest_height
from sim.rigs import board_on_table, build_turntable
from sim.scenes import PAPER_SCENES, generate_scene
from sim.world import PartPlacement, SceneError, WorldSpec, build_world, camera_xml, look_at


def top_down_pca_extents(points_world: np.ndarray) -> tuple[float, float]:
    """Spread (max - min) of table-plane points along their two principal axes, written here
    independently of perception/geometry.py."""
    xy = points_world[:, :2] - points_world[:, :2].mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov(xy.T))
    proj = xy @ vecs
    spread = proj.max(axis=0) - proj.min(axis=0)
    return float(spread.max()), float(spread.min())


@pytest.mark.parametrize("cls", part_names())
def test_rendered_part_extents_match_the_data_file(cls):
    """Noise off, a camera 0.30 m straight above the resting part: the PCA extents of its
    back-projected points lie inside the data file's footprint range (within 5 %)."""
    intr = d455_intrinsics(1280, 720)
    spec = get_part(cls)
    centre = np.array([0.0, -0.45, 0.0])
    T_world_part = make_T(p=centre + [0.0, 0.0, rest_height(spec)])
    cam = camera_xml("probe", look_at(centre + [0.0, 0.0, 0.30], centre, up=np.array([0.0, 1.0, 0.0])), intr)
    world = build_world(WorldSpec(with_arm=False, resolution=(1280, 720), extra_cameras=cam,
                                  extra_camera_intrinsics={"probe": intr},
                                  parts=(PartPlacement(cls, T_world_part),)))
    _, depth, ids = world.render("probe")
    v, u = np.nonzero((ids == 0) & (depth > 0))
    z = depth[v, u]
    pts_cam = np.column_stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z])
    pts = transform_points(world.camera_pose("probe"), pts_cam)
    major, minor = top_down_pca_extents(pts)
    (maj_lo, maj_hi), (min_lo, min_hi) = footprint_extents(spec)
    assert 0.95 * maj_lo <= major <= 1.05 * maj_hi, (major, maj_lo, maj_hi)
    assert 0.95 * min_lo <= minor <= 1.05 * min_hi, (minor, min_lo, min_hi)
    world.close()


def _scene_images(seed):
    scene = generate_scene(PAPER_SCENES[1], np.random.default_rng(seed), seed=seed, resolution=(320, 180))
    rgb, depth, ids = scene.world.render()
    return scene, rgb, depth, ids


def test_same_seed_same_scene_and_images():
    a, rgb_a, depth_a, ids_a = _scene_images(11)
    b, rgb_b, depth_b, ids_b = _scene_images(11)
    for ta, tb in zip(a.truths, b.truths):
        np.testing.assert_array_equal(ta.T_world_part, tb.T_world_part)
    np.testing.assert_array_equal(rgb_a, rgb_b)
    np.testing.assert_array_equal(depth_a, depth_b)
    np.testing.assert_array_equal(ids_a, ids_b)
    c, rgb_c, _, _ = _scene_images(12)
    assert not np.allclose(a.truths[0].T_world_part, c.truths[0].T_world_part)
    assert not np.array_equal(rgb_a, rgb_c)


def test_scene_parts_settle_at_rest_on_the_table_and_are_seen():
    scene, _, depth, ids = _scene_images(5)
    assert [t.cls for t in scene.truths] == list(PAPER_SCENES[1])
    for t in scene.truths:
        spec = get_part(t.cls)
        assert abs(t.T_world_part[2, 3] - rest_height(spec)) < 0.004   # resting, not floating or sunk
        assert t.visible_fraction is not None and t.visible_fraction > 0.9   # no overlaps
        assert (ids == t.index).sum() > 10
    # settled: nothing moves any more
    before = [scene.world.part_pose(k) for k in range(len(scene.truths))]
    scene.world.step(250)
    for k, T in enumerate(before):
        assert np.linalg.norm(scene.world.part_pose(k)[:3, 3] - T[:3, 3]) < 5e-4


def test_removed_part_leaves_the_view():
    scene, _, _, _ = _scene_images(6)
    scene.world.remove_part(0)
    _, _, ids = scene.world.render()
    assert not (ids == 0).any()
    assert [t.index for t in scene.present()] == list(range(1, len(scene.truths)))


def test_unknown_class_is_refused_with_the_known_names():
    with pytest.raises(SceneError, match="screw_a"):
        generate_scene(["screw_z"], np.random.default_rng(0), resolution=(320, 180))


def test_more_parts_than_fit_is_refused():
    with pytest.raises(SceneError, match="fewer parts"):
        generate_scene(["gear_b"] * 40, np.random.default_rng(0), resolution=(320, 180))


def test_empty_scene_is_refused():
    with pytest.raises(SceneError, match="at least one part"):
        generate_scene([], np.random.default_rng(0))


def test_turntable_turns_the_part_in_front_of_a_static_camera():
    rig = build_turntable("nut_a", np.random.default_rng(0), resolution=(320, 180), noise=None)
    frames = list(rig.frames(n_frames=8, revolutions=2.0))
    poses = [f.meta["T_world_part"] for f in frames]
    cams = [f.meta["T_world_cam"] for f in frames]
    np.testing.assert_allclose(cams[0], cams[-1])                        # the camera does not move
    np.testing.assert_allclose(poses[0][:3, 3], poses[3][:3, 3], atol=1e-9)   # part turns in place
    angle = np.arctan2(poses[1][1, 0], poses[1][0, 0]) - np.arctan2(poses[0][1, 0], poses[0][0, 0])
    assert np.isclose(np.mod(angle, 2 * np.pi), 2 * np.pi * 2 / 8)
    assert all((f.meta["instance_ids"] == 0).sum() > 20 for f in frames)
    assert all(f.q is None for f in frames)


def test_board_texture_lies_in_the_target_frame():
    img = np.zeros((300, 400, 3), np.uint8)
    img[:150, :200] = (255, 0, 0)
    img[:150, 200:] = (0, 255, 0)
    img[150:, :200] = (0, 0, 255)
    img[150:, 200:] = (255, 255, 255)
    board = board_on_table(img, 0.20, 0.15, yaw_rad=0.4)
    from sim.layout import HOME_Q

    world = build_world(WorldSpec(resolution=(640, 360), board=board))
    world.set_arm_q(HOME_Q)
    rgb, depth, _ = world.render()
    intr = world.camera_intrinsics()
    T_cam_target = np.linalg.inv(world.camera_pose()) @ board.T_world_target
    for (fx, fy), colour in [((0.25, 0.25), (255, 0, 0)), ((0.75, 0.25), (0, 255, 0)),
                             ((0.25, 0.75), (0, 0, 255)), ((0.75, 0.75), (255, 255, 255))]:
        p = transform_points(T_cam_target, [fx * 0.20, fy * 0.15, 0.0])[0]
        u, v = int(round(intr.fx * p[0] / p[2] + intr.cx)), int(round(intr.fy * p[1] / p[2] + intr.cy))
        np.testing.assert_array_equal(rgb[v, u], colour)
        assert abs(depth[v, u] - p[2]) < 5e-4
