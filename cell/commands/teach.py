"""`caliper-cell teach`: the arm circles one part with the wrist camera, masks every view and enrolls it."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from perception.frames import COARSE_LABELS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "teach", help="teach a new part on the cell: the arm captures, masks and enrolls it (no labelling, no code)",
        description="Put ONE part on the empty table where the camera sees it from home. The cell finds it, moves the "
                    "wrist camera over a collision-checked set of views around it (azimuths x elevations, inside the "
                    "D455's depth range; views the arm cannot reach are skipped and counted), masks every view "
                    "automatically and refuses implausible masks, asks you to turn the part onto its other stable "
                    "faces (Enter to continue, s to skip), then enrolls the class into the inventory (the other "
                    "classes' banks stay byte-identical) and prints how separable it is from the classes of its "
                    "coarse category. Every view is saved in the benchmark layout with its flange pose (re-enroll "
                    "offline with `caliper-cell enroll --images DIR`), with a contact sheet PNG. On hardware a "
                    "preflight runs first and the first move home is slow, after you confirm. Ctrl-C stops the arm; "
                    "what was captured stays on disk and the inventory is unchanged.")
    p.add_argument("--config", type=Path, default=None,
                   help="cell TOML (required on hardware; with --sim default: the built-in UR5e cell)")
    p.add_argument("--inventory", type=Path, required=True,
                   help="inventory directory to enroll into; a new (missing or empty) one is created with the shipped "
                        "inventory's backbone, head and fusion and no classes")
    p.add_argument("--name", default=None, help="the new class's name (with --sim default: the sim class)")
    p.add_argument("--coarse", choices=COARSE_LABELS, default=None,
                   help="its coarse category (with --sim default: the sim class's)")
    p.add_argument("--sim", default=None, metavar="CLASS",
                   help="teach in the MuJoCo cell: part CLASS (sim/data/parts.toml) on the empty table; the simulated "
                        "operator turns it onto each of its stable poses")
    p.add_argument("--at", default=None, metavar="X,Y",
                   help="with --sim: where the part lies (base frame, mm; default the parts area's centre)")
    p.add_argument("--through-rtde", action="store_true",
                   help="with --sim: drive the arm with the real driver (UrRtdeArm) through the loopback UR controller")
    p.add_argument("--replace", action="store_true", help="teach a class that is already enrolled again (its bank "
                                                          "is replaced once the new one is ready)")
    p.add_argument("--captures", type=Path, default=None,
                   help="folder for the views (default runs/teach-NAME-YYYYmmdd-HHMMSS)")
    p.add_argument("--azimuths", type=int, default=None, help="camera positions around the part per elevation (default 8)")
    p.add_argument("--elevations", default=None, metavar="DEG,DEG",
                   help="camera elevations above the table, deg (default 80,65,50)")
    p.add_argument("--distance-mm", type=float, default=None,
                   help="camera to part, mm (default 600; at least 550: the D455 sees no depth nearer than 520)")
    p.add_argument("--faces", type=int, default=None, help="stable faces to ask for at most (default 3)")
    p.add_argument("--min-views", type=int, default=None,
                   help="accepted views the class needs over all faces, else it is refused (default 8)")
    p.add_argument("--seed", type=int, default=0, help="with --sim: the simulation's noise seed")
    p.add_argument("--yes", action="store_true", help="on hardware: answer yes to the preflight's questions")
    p.add_argument("--report", type=Path, default=None, help="write the JSON summary here too")
    p.set_defaults(func=run)


def teach_params(args: argparse.Namespace):
    """TeachParams from the command's options (defaults where not given)."""
    from dataclasses import replace

    from cell.teach import TeachParams

    changes = {}
    if args.azimuths is not None:
        changes["azimuths"] = args.azimuths
    if args.elevations is not None:
        try:
            changes["elevations_deg"] = tuple(float(v) for v in args.elevations.split(","))
        except ValueError as err:
            raise ValueError(f"--elevations must be comma-separated degrees, e.g. 80,65,50, got {args.elevations!r}") from err
    if args.distance_mm is not None:
        changes["distance_m"] = args.distance_mm / 1000.0
    if args.faces is not None:
        changes["max_faces"] = args.faces
    if args.min_views is not None:
        changes["min_views"] = args.min_views
    return replace(TeachParams(), **changes)


def parse_xy_mm(text: str) -> tuple[float, float]:
    """'X,Y' (mm) -> (x, y) in metres."""
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError as err:
        raise ValueError(f"--at must be X,Y in millimetres (base frame), e.g. 0,-450, got {text!r}") from err
    return x / 1000.0, y / 1000.0


def run(args: argparse.Namespace) -> int:
    from cell.artifacts import ArtifactError, load_recognizer
    from cell.config import ConfigError
    from cell.records import new_run_dir
    from cell.report import write_report
    from cell.preflight import PreflightFailed
    from cell.teach import TeachRefused, separability_lines
    from motion.arm import ArmError
    from motion.errors import PlanRejected
    from perception.frames import CameraError
    from sim.world import SceneError

    if args.sim is None and (args.at or args.through_rtde):
        print("caliper-cell teach: --at and --through-rtde go with --sim CLASS", file=sys.stderr)
        return 2
    try:
        params = teach_params(args)
        if args.sim is not None:
            from sim.parts import get_part

            try:
                spec = get_part(args.sim)
            except KeyError as err:
                raise ConfigError(str(err)) from err
            name, coarse = args.name or args.sim, args.coarse or spec.coarse
        else:
            if args.config is None or not (args.name and args.coarse):
                raise ConfigError("on hardware teach needs --config cell.toml, --name NAME and --coarse "
                                  f"{{{','.join(COARSE_LABELS)}}} (or --sim CLASS for the simulated cell)")
            name, coarse = args.name, args.coarse
        if not (args.inventory / "manifest.json").is_file():
            if args.inventory.exists() and any(args.inventory.iterdir()):
                raise ConfigError(f"--inventory {args.inventory} is a folder that holds no inventory (no manifest.json)"
                                  "; give an inventory directory, or a new one to create")
            new_inventory_like_shipped(args.inventory)
            print(f"created {args.inventory}: no classes yet, the shipped inventory's backbone, head and fusion")
        recognizer = load_recognizer(str(args.inventory))
    except (ConfigError, ArtifactError, ValueError) as err:
        print(f"caliper-cell teach: {err}", file=sys.stderr)
        return 2
    captures = args.captures or new_run_dir("runs", f"teach-{name}")
    print(f"teaching {name} ({coarse}) into {args.inventory}; views -> {captures}")
    started = time.perf_counter()
    try:
        if args.sim is not None:
            xy = parse_xy_mm(args.at) if args.at else None
            result = teach_in_sim(args.sim, name, coarse, recognizer, captures, params, config_path=args.config,
                                  xy_m=xy, replace=args.replace, seed=args.seed, through_rtde=args.through_rtde)
        else:
            result = teach_on_hardware(args.config, name, coarse, recognizer, captures, params, args.replace, args.yes)
    except (ConfigError, ArtifactError, SceneError, TeachRefused, ValueError, ImportError, PreflightFailed,
            CameraError, PlanRejected, ArmError) as err:
        print(f"caliper-cell teach: {err}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - started
    summary = dict(result.to_dict(), command_wall_s=wall)
    print(f"{result.faces} face(s), {result.views_planned} views planned, {len(result.views_skipped)} skipped "
          f"(unreachable or refused), {len(result.captures)} taken, {result.accepted} accepted")
    if result.contact_sheet:
        print(f"contact sheet: {result.contact_sheet}")
    write_report(args.report, summary)
    if result.status == "enrolled":
        print(f"enrolled {name}: {result.accepted} views ({result.n_support} support rows with their lamp copies), "
              f"{result.n_reliable} reliable sizes -> {args.inventory} ({wall:.0f} s)")
        for line in separability_lines(result.separability, name):
            print(line)
        return 0
    print(f"caliper-cell teach: {name} not enrolled ({result.status}): {result.reason}; the views taken are in "
          f"{captures}", file=sys.stderr)
    return 130 if result.status == "interrupted" else 1 if result.status == "fault" else 2


def new_inventory_like_shipped(root: Path) -> None:
    """An empty inventory at `root` with the shipped inventory's backbone, head, fusion, segmenter
    and support budget (perception/data/default_inventory), so taught classes embed as its do."""
    from perception.fusion import FusionParams
    from perception.inventory import Inventory
    from perception.recognizer import DEFAULT_INVENTORY

    shipped = Inventory.load(DEFAULT_INVENTORY).manifest
    backbone = {k: v for k, v in shipped["backbone"].items() if k != "file"}
    Inventory.create(root, backbone, head_file=DEFAULT_INVENTORY / shipped["head"]["file"],
                     fusion=FusionParams.from_dict(shipped["fusion"]), segmenter=shipped["segmenter"],
                     support_k=shipped["support"]["k"], support_seed=shipped["support"]["seed"],
                     provenance={"built_by": "caliper-cell teach (a new inventory like the shipped one)"})


def teach_in_sim(cls: str, name: str, coarse: str, recognizer, captures: Path, params, config_path: Path | None = None,
                 xy_m: tuple[float, float] | None = None, replace: bool = False, seed: int = 0,
                 through_rtde: bool = False, on_view=None, extra_parts: tuple = (), device_kwargs: dict | None = None):
    """Teach sim part `cls` (lying at xy_m, base frame m; default the parts area's centre) on the
    simulated cell of `config_path` (default the built-in one), through the in-process simulated arm
    or (through_rtde) UrRtdeArm and the loopback controller. `extra_parts`: more (class, x, y, yaw)
    placements (m, rad) on the table (to see the routine refuse them); `device_kwargs`: passed to
    cell.sim_cell.sim_devices (a camera that stalls, an arm observer). Returns the TeachResult."""
    import numpy as np

    from cell.artifacts import load_cell_calibration
    from cell.config import CellConfig, load_config
    from cell.sim_cell import build_placed_scene, sim_devices
    from cell.teach import SimOperator, TeachRoutine
    from sim.d455 import d455_intrinsics

    config = load_config(config_path) if config_path else CellConfig()
    calibration = load_cell_calibration(config, d455_intrinsics(*config.camera_resolution), simulated=True)
    x, y = xy_m if xy_m is not None else tuple(float(v) for v in config.parts_area_centre_m)
    rng = np.random.default_rng(seed)
    scene = build_placed_scene([(cls, x, y, float(rng.uniform(0, np.pi)))] + list(extra_parts), config)
    controller = None
    try:
        if through_rtde:
            from cell.rtde_cell import launch_cell_controller, rtde_devices

            controller = launch_cell_controller(config)
            devices, _, _ = rtde_devices(scene, config, recognizer, calibration.T_flange_cam, seed=seed)
        else:
            devices, _, _ = sim_devices(scene, config, recognizer, calibration.T_flange_cam, seed=seed,
                                             **(device_kwargs or {}))
        operator = SimOperator(scene.world, 0, cls, np.random.default_rng(seed + 1))
        bar = None if on_view is not None else _ProgressBar()
        try:
            return TeachRoutine(devices, config, name, coarse, captures, params, operator=operator, replace=replace,
                                on_view=on_view or bar).run()
        finally:
            if bar is not None:
                bar.close()
    finally:
        if controller is not None:
            controller.stop()
        scene.world.close()


class _ProgressBar:
    """An on_view callback drawing a tqdm bar over the views taken; `close()` when done."""

    def __init__(self) -> None:
        from tqdm import tqdm

        self.bar = tqdm(desc="views", unit="view", leave=False)

    def __call__(self, capture) -> None:
        self.bar.update(1)
        self.bar.set_postfix_str(f"face {capture.view.face}" + ("" if capture.accepted else " (refused)"))

    def close(self) -> None:
        self.bar.close()


def teach_on_hardware(config_path: Path, name: str, coarse: str, recognizer, captures: Path, params,
                      replace: bool, yes: bool):
    """The routine on the real UR arm and D455 of `config_path`, after the preflight and the slow
    first move home (cell.hardware_cell.hardware_devices)."""
    from cell.hardware_cell import hardware_devices
    from cell.teach import TeachRoutine

    devices, config = hardware_devices(config_path, recognizer, yes, command="teach")
    bar = _ProgressBar()
    try:
        return TeachRoutine(devices, config, name, coarse, captures, params, replace=replace, on_view=bar).run()
    finally:
        bar.close()
