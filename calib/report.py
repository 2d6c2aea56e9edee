"""The calibration report: per-view residuals (px, mm, deg), the consistency spread, which
views were rejected and why, the closed-form comparison, and a PNG plot."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from calib.handeye import HandEyeResult
from motion.transforms import rotation_angle_between


def transform_error(T: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """(rotation error deg, translation error mm) of T against T_ref."""
    return (float(np.rad2deg(rotation_angle_between(T[:3, :3], T_ref[:3, :3]))),
            float(1000.0 * np.linalg.norm(T[:3, 3] - T_ref[:3, 3])))


def point_error_mm(T_flange_cam: np.ndarray, T_ref: np.ndarray, intrinsics, depth_m: float = 0.4) -> float:
    """RMS displacement (mm) in `flange` of points back-projected with T_flange_cam instead of
    T_ref: a 5 x 5 grid of pixels over the image at depth_m along the optical axis. This is
    the error back-projection sees, rotation and translation together."""
    u, v = np.meshgrid(np.linspace(0, intrinsics.width - 1, 5), np.linspace(0, intrinsics.height - 1, 5))
    rays = np.stack([(u.ravel() - intrinsics.cx) / intrinsics.fx, (v.ravel() - intrinsics.cy) / intrinsics.fy,
                     np.ones(u.size)], axis=1)
    p_cam = depth_m * rays
    d = (p_cam @ T_flange_cam[:3, :3].T + T_flange_cam[:3, 3]) - (p_cam @ T_ref[:3, :3].T + T_ref[:3, 3])
    return float(1000.0 * np.sqrt(np.mean(np.sum(d**2, axis=1))))


def report_dict(result: HandEyeResult, true_T_flange_cam: np.ndarray | None = None, intrinsics=None) -> dict:
    """JSON-able summary. With the ground truth (simulation), adds errors of the refined and of
    every closed-form result, the best closed-form method and the ratios; with intrinsics too,
    the back-projection point error at 0.4 m (`point_error_mm`) of each."""
    out = {
        "method": result.method,
        "views_used": len(result.views_used),
        "views_rejected": {str(k): v for k, v in result.views_rejected.items()},
        "rms_px": result.rms_px,
        "consistency_spread_mm": result.consistency.rms_mm,
        "consistency_spread_deg": result.consistency.rms_deg,
        "consistency_max_mm": result.consistency.max_mm,
        "rotation_std_deg": result.rotation_std_deg,
        "translation_std_mm": result.translation_std_mm,
        "rotation_spread_deg": [float(s) for s in result.rotation_spread_deg],
        "best_closed_form_by_consistency": result.best_closed_form,
        "per_view": [{"index": v.index, "used": v.used, "n_corners": v.n_corners, "rms_px": v.rms_px,
                      "consistency_mm": v.consistency_mm, "consistency_deg": v.consistency_deg,
                      "rejected": result.views_rejected.get(v.index)} for v in result.per_view],
        "closed_form": {m: {"spread_mm": c.spread_mm, "spread_deg": c.spread_deg} for m, c in result.closed_form.items()},
        "T_flange_cam": result.T_flange_cam.tolist(),
    }
    if true_T_flange_cam is not None:
        rot, trans = transform_error(result.T_flange_cam, true_T_flange_cam)
        out["rotation_error_deg"], out["translation_error_mm"] = rot, trans
        errs = {m: transform_error(c.T_flange_cam, true_T_flange_cam) for m, c in result.closed_form.items()}
        for m, (r, t) in errs.items():
            out["closed_form"][m].update({"rotation_error_deg": r, "translation_error_mm": t})
        if errs:
            # best by the larger of the two errors relative to the acceptance limits (0.05 deg, 0.5 mm)
            best = min(errs, key=lambda m: max(errs[m][0] / 0.05, errs[m][1] / 0.5))
            out["opencv_best_method"] = best
            out["opencv_best_rotation_error_deg"], out["opencv_best_translation_error_mm"] = errs[best]
            out["opencv_min_rotation_error_deg"] = min(e[0] for e in errs.values())
            out["opencv_min_translation_error_mm"] = min(e[1] for e in errs.values())
            out["rotation_improvement"] = out["opencv_min_rotation_error_deg"] / max(rot, 1e-12)
            out["translation_improvement"] = out["opencv_min_translation_error_mm"] / max(trans, 1e-12)
        if intrinsics is not None and errs:
            out["point_error_mm"] = point_error_mm(result.T_flange_cam, true_T_flange_cam, intrinsics)
            pts = {m: point_error_mm(c.T_flange_cam, true_T_flange_cam, intrinsics) for m, c in result.closed_form.items()}
            out["opencv_min_point_error_mm"] = min(pts.values())
            out["point_error_improvement"] = out["opencv_min_point_error_mm"] / max(out["point_error_mm"], 1e-12)
    return out


def format_report(result: HandEyeResult) -> str:
    """Human-readable table of the per-view residuals and the summary."""
    lines = [f"hand-eye ({result.method}): {len(result.views_used)} views used, {len(result.views_rejected)} rejected",
             f"  reprojection {result.rms_px:.3f} px RMS; consistency spread {result.consistency.rms_mm:.2f} mm / "
             f"{result.consistency.rms_deg:.3f} deg RMS (max {result.consistency.max_mm:.2f} mm)",
             f"  uncertainty (1 sigma, worst axis): {result.rotation_std_deg:.4f} deg, {result.translation_std_mm:.3f} mm",
             f"  rotation spread {', '.join(f'{s:.1f}' for s in result.rotation_spread_deg)} deg",
             "  view  used  corners  rms_px  cons_mm  cons_deg"]
    for v in result.per_view:
        lines.append(f"  {v.index:4d}  {'yes' if v.used else 'no ':>4s}  {v.n_corners:7d}  {v.rms_px:6.3f}  "
                     f"{v.consistency_mm:7.2f}  {v.consistency_deg:8.3f}")
    for i, why in result.views_rejected.items():
        lines.append(f"  rejected view {i}: {why}")
    for m, c in result.closed_form.items():
        lines.append(f"  closed form {m:10s}: spread {c.spread_mm:.2f} mm / {c.spread_deg:.3f} deg")
    return "\n".join(lines)


def plot_report(result: HandEyeResult, path: str | Path) -> Path:
    """PNG with per-view reprojection RMS (px), consistency (mm, deg) and all corner residuals."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = [v.index for v in result.per_view]
    colours = ["tab:blue" if v.used else "tab:red" for v in result.per_view]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    for ax, values, label in ((axes[0, 0], [v.rms_px for v in result.per_view], "reprojection RMS (px)"),
                              (axes[0, 1], [v.consistency_mm for v in result.per_view], "board pose off common (mm)"),
                              (axes[1, 0], [v.consistency_deg for v in result.per_view], "board pose off common (deg)")):
        ax.bar(range(len(idx)), values, color=colours)
        ax.set_xticks(range(len(idx)), [str(i) for i in idx], fontsize=7)
        ax.set_xlabel("view (red: rejected)")
        ax.set_ylabel(label)
    ax = axes[1, 1]
    for i, r in result.residuals_px.items():
        ax.scatter(r[:, 0], r[:, 1], s=4, color="tab:blue" if i in result.views_used else "tab:red", alpha=0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("du (px)")
    ax.set_ylabel("dv (px)")
    ax.set_title("corner residuals")
    fig.suptitle(f"hand-eye {result.method}: {len(result.views_used)} views, {result.rms_px:.3f} px RMS, "
                 f"spread {result.consistency.rms_mm:.2f} mm, sigma {result.rotation_std_deg:.3f} deg / "
                 f"{result.translation_std_mm:.2f} mm")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
