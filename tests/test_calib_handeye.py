"""Hand-eye solve: accuracy against closed-form OpenCV, refusals of degenerate data, outliers."""
import numpy as np
import pytest

from calib.errors import DegenerateData
from calib.handeye import CLOSED_FORM_METHODS, closed_form_hand_eye, solve_hand_eye
from calib.poses import sample_viewpoints
from calib.report import report_dict, transform_error
from calib.synthetic import reference_scene, synthesize_dataset, synthesize_view
from motion.transforms import inv_T, make_T, rot_z, transform_points

SCENE = reference_scene()


def dataset(seed: int, n: int = 20, noise_px: float = 0.25, robot_rot_deg: float = 0.01, robot_trans_m: float = 5e-5,
            cams=None):
    rng = np.random.default_rng(seed)
    if cams is None:
        cams = sample_viewpoints(SCENE.board, SCENE.intrinsics, SCENE.T_base_target, n, rng)
    return synthesize_dataset(SCENE.board, SCENE.intrinsics, cams, SCENE.T_flange_cam, SCENE.T_base_target, rng,
                              noise_px=noise_px, robot_rot_deg=robot_rot_deg, robot_trans_m=robot_trans_m)


def solve(ds, **kw):
    return solve_hand_eye(ds.views, ds.T_base_flange, SCENE.intrinsics, outline_target=SCENE.board.outline_target(), **kw)


def test_closed_form_methods_exact_without_noise_and_method_keyword_reaches_opencv():
    ds = dataset(0, n=12, noise_px=0.0, robot_rot_deg=0.0, robot_trans_m=0.0)
    cts = [v.T_cam_target for v in ds.views]
    for method in CLOSED_FORM_METHODS:
        rot, trans = transform_error(closed_form_hand_eye(ds.T_base_flange, cts, method=method), SCENE.T_flange_cam)
        assert rot < 1e-5 and trans < 1e-4, method
    noisy = dataset(1, n=12)
    cts = [v.T_cam_target for v in noisy.views]
    results = {m: closed_form_hand_eye(noisy.T_base_flange, cts, method=m) for m in CLOSED_FORM_METHODS}
    # if the keyword were lost every call would silently run TSAI
    assert not np.allclose(results["TSAI"], results["DANIILIDIS"], atol=1e-9)
    with pytest.raises(ValueError, match="unknown hand-eye method"):
        closed_form_hand_eye(noisy.T_base_flange, cts, method="tsai_typo")


def test_refined_meets_accuracy_and_beats_best_closed_form():
    """20 views, 0.25 px corner noise (D455-like), 0.01 deg / 0.05 mm robot noise, 6 data sets.

    OpenCV gets the benefit of the doubt: its error per metric is the smallest over all five
    methods (with ground truth), not the method the solver would pick."""
    rows = []
    for seed in range(6):
        ds = dataset(100 + seed)
        result = solve(ds)
        rep = report_dict(result, SCENE.T_flange_cam, SCENE.intrinsics)
        rows.append((rep["rotation_error_deg"], rep["translation_error_mm"], rep["point_error_mm"],
                     rep["opencv_min_rotation_error_deg"], rep["opencv_min_translation_error_mm"],
                     rep["opencv_min_point_error_mm"]))
        assert result.views_rejected == {}
        assert result.rotation_spread_deg[1] > 15.0
    rows = np.array(rows)
    med = np.median(rows, axis=0)
    ratio = med[3:] / med[:3]
    print(f"\nrefined median {med[0]:.4f} deg {med[1]:.3f} mm, point error at 0.4 m {med[2]:.3f} mm; "
          f"best closed form {med[3]:.4f} deg {med[4]:.3f} mm, {med[5]:.3f} mm; "
          f"ratio rotation {ratio[0]:.2f} translation {ratio[1]:.2f} point {ratio[2]:.2f}")
    assert med[0] <= 0.05 and med[1] <= 0.5
    assert rows[:, 0].max() <= 0.1 and rows[:, 1].max() <= 0.5
    assert ratio[1] >= 2.0
    # Rotation alone (and so the point error, which rotation dominates at 0.4 m): with 0.25 px
    # corners and 0.01 deg flange noise the closed forms are already close to efficient in
    # rotation; the refinement wins by 1.75x on these six sets, not 2x (1.4x before the pose
    # sets' distance spread was widened; see bench/bench_handeye.py --regime hardware).
    assert ratio[0] >= 1.2 and ratio[2] >= 1.5


def test_uncertainty_estimate_matches_the_actual_error_scale():
    z_rot, z_trans = [], []
    for seed in range(4):
        ds = dataset(200 + seed)
        r = solve(ds)
        rot, trans = transform_error(r.T_flange_cam, SCENE.T_flange_cam)
        z_rot.append(rot / r.rotation_std_deg)
        z_trans.append(trans / r.translation_std_mm)
    # worst-axis 1-sigma: errors should be of that order, neither 10x larger nor 10x smaller
    assert 0.1 < np.median(z_rot) < 3.0 and 0.1 < np.median(z_trans) < 3.0


def test_refuses_fewer_than_three_views():
    ds = dataset(3, n=20)
    with pytest.raises(DegenerateData, match="at least 3") as info:
        solve_hand_eye(ds.views[:2], ds.T_base_flange[:2], SCENE.intrinsics)
    assert info.value.problem == "too_few_views"


def test_refuses_rotations_about_one_axis():
    """Camera turned only about the board normal (a vertical axis): the hand-eye rotation is undetermined."""
    board_centre = transform_points(SCENE.T_base_target, SCENE.board.centre_target[None])[0]
    T0 = make_T(SCENE.T_base_target[:3, :3], board_centre - SCENE.T_base_target[:3, :3] @ [0, 0, 0.33])
    cams = []
    for k, yaw in enumerate(np.deg2rad(np.linspace(-40, 40, 12))):
        T = T0.copy()
        T[:3, :3] = T0[:3, :3] @ rot_z(yaw)
        T[:3, 3] += [0.01 * np.sin(k), 0.01 * np.cos(k), 0.0]
        cams.append(T)
    ds = dataset(4, cams=np.array(cams))
    with pytest.raises(DegenerateData, match="too little rotation spread") as info:
        solve(ds)
    assert info.value.problem == "rotation_spread"


def _with_target_poses(ds, transform):
    views = [v for v in ds.views]
    for v in views:
        v.T_cam_target = transform(v.T_cam_target)
    return views


@pytest.mark.parametrize("mistake, problem, phrase", [
    ("invert_flange", "inverted_flange_poses", "flange poses look inverted"),
    ("invert_target", "inverted_target_poses", "board poses look inverted"),
    ("invert_both", "inverted_both", "both pose lists look inverted"),
    ("flange_mm", "millimetres", "look like millimetres"),
    ("target_mm", "millimetres", "look like millimetres"),
])
def test_refuses_convention_and_unit_mistakes_naming_them(mistake, problem, phrase):
    ds = dataset(5, n=15)
    bf = ds.T_base_flange.copy()
    views = ds.views
    if mistake in ("invert_flange", "invert_both"):
        bf = np.array([inv_T(T) for T in bf])
    if mistake in ("invert_target", "invert_both"):
        views = _with_target_poses(ds, inv_T)
    if mistake == "flange_mm":
        bf[:, :3, 3] *= 1000.0
    if mistake == "target_mm":
        views = _with_target_poses(ds, lambda T: make_T(T[:3, :3], 1000.0 * T[:3, 3]))
    with pytest.raises(DegenerateData, match=phrase) as info:
        solve_hand_eye(views, bf, SCENE.intrinsics, outline_target=SCENE.board.outline_target())
    assert info.value.problem == problem


def test_board_moved_is_refused_as_inconsistent():
    ds = dataset(6, n=16)
    moved = make_T(rot_z(np.deg2rad(8.0)), [0.03, -0.02, 0.0])
    views = ds.views
    for v in views[8:]:            # half the views see the board after it was knocked
        v.T_cam_target = v.T_cam_target @ moved
    with pytest.raises(DegenerateData, match="inconsistent hand-eye data") as info:
        solve_hand_eye(views, ds.T_base_flange, SCENE.intrinsics, outline_target=SCENE.board.outline_target())
    assert info.value.problem == "inconsistent"


def test_one_bad_flange_pose_is_rejected_with_its_reason_and_result_stays_accurate():
    ds = dataset(7, n=18)
    bf = ds.T_base_flange.copy()
    bf[5, :3, 3] += [0.015, -0.01, 0.0]      # a pose read while the arm was still moving
    r = solve_hand_eye(ds.views, bf, SCENE.intrinsics, outline_target=SCENE.board.outline_target())
    assert 5 in r.views_rejected and "outlier" in r.views_rejected[5]
    assert 5 not in r.views_used and len(r.views_used) == 17
    rot, trans = transform_error(r.T_flange_cam, SCENE.T_flange_cam)
    assert rot < 0.1 and trans < 0.5


def test_detector_rejections_are_carried_into_the_result():
    ds = dataset(8, n=16)
    rng = np.random.default_rng(0)
    weak = synthesize_view(SCENE.board, SCENE.intrinsics, ds.views[0].T_cam_target, rng)
    weak.accepted, weak.reason, weak.detail = False, "motion_blur", "sharpness 0.05 below 0.09"
    views = [weak] + ds.views[1:]
    r = solve_hand_eye(views, ds.T_base_flange, SCENE.intrinsics, outline_target=SCENE.board.outline_target())
    assert r.views_rejected[0].startswith("motion_blur")
    assert 0 not in r.views_used


def test_noise_levels_are_estimated_so_precise_data_is_weighted_as_precise():
    """Corners good to 0.05 px and flange poses to 1e-4 deg / 1 um (the simulated cell's
    regime): the refinement must find those noise levels itself (the configured 0.3 px /
    0.02 deg were used as fixed weights before). On these i.i.d. synthetic corners the fixed
    weights cost little in rotation (medians 0.0034 vs 0.0041 deg over 8 sets); on the
    rendered cell's views they cost 2-3x (calibrate --sim: 0.0102 -> 0.0030 deg)."""
    from calib.refine import RefineOptions, refine_hand_eye

    rows = []
    for seed in range(4):
        ds = dataset(300 + seed, n=15, noise_px=0.05, robot_rot_deg=1e-4, robot_trans_m=1e-6)
        result = solve(ds)
        rep = report_dict(result, SCENE.T_flange_cam)
        rows.append((rep["rotation_error_deg"], rep["opencv_min_rotation_error_deg"],
                     rep["translation_error_mm"], rep["opencv_min_translation_error_mm"]))
    med = np.median(np.array(rows), axis=0)
    assert med[1] / med[0] >= 1.3 and med[3] / med[2] >= 2.0
    assert med[0] <= 0.01 and med[2] <= 0.05
    ref = refine_hand_eye(ds.T_base_flange, ds.views, SCENE.intrinsics, result.T_flange_cam, result.T_base_target,
                          options=RefineOptions())
    assert 0.035 < ref.noise["corner_sigma_px"] < 0.07
    assert ref.noise["robot_rot_sigma_deg"] < 2e-3      # configured 0.02; the data says ~1e-4


def test_corner_noise_is_estimated_per_view_so_poor_views_weigh_less():
    """Four of fifteen views with 10x noisier corners (a shadowed or distant view): the per-view
    estimate finds them and weighs them down; a single pooled sigma lets them pull as hard as
    the good views (measured: median 0.0025 deg / 0.007 mm against 0.0057 deg / 0.048 mm)."""
    from calib.refine import RefineOptions, refine_hand_eye

    errors = {True: [], False: []}
    for seed in range(3):
        ds = dataset(400 + seed, n=15, noise_px=0.05, robot_rot_deg=1e-4, robot_trans_m=1e-6)
        rng = np.random.default_rng(seed)
        views = list(ds.views)
        for k in (1, 5, 9, 13):
            views[k] = synthesize_view(SCENE.board, SCENE.intrinsics, ds.views[k].T_cam_target, rng, noise_px=0.5)
        start = solve_hand_eye(views, ds.T_base_flange, SCENE.intrinsics, outline_target=SCENE.board.outline_target())
        for per_view in (True, False):
            ref = refine_hand_eye(ds.T_base_flange, views, SCENE.intrinsics, start.T_flange_cam, start.T_base_target,
                                  options=RefineOptions(per_view_corner_noise=per_view))
            errors[per_view].append(transform_error(ref.T_flange_cam, SCENE.T_flange_cam))
            if per_view:
                sig = ref.view_corner_sigma_px
                assert all(0.3 < sig[k] < 0.8 for k in (1, 5, 9, 13)), sig
                assert all(0.03 < s < 0.08 for k, s in sig.items() if k not in (1, 5, 9, 13)), sig
    per_view, pooled = np.median(errors[True], axis=0), np.median(errors[False], axis=0)
    assert per_view[0] < 0.8 * pooled[0] and per_view[1] < 0.8 * pooled[1], (per_view, pooled)
