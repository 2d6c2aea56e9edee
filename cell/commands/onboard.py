"""`caliper-cell onboard`: build an inventory from onboarding data (perception.benchmark), or with
--live on the cell itself: every class taught in turn by the arm (cell/onboard_live.py)."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from perception.benchmark.cli import register_onboard


def register(sub: argparse._SubParsersAction) -> None:
    register_onboard(sub)
    p = sub.choices["onboard"]
    p.description += (" With --live: build the inventory from nothing on the cell: each class is taught in turn "
                      "(`caliper-cell teach`: the arm circles the part, masks and views are automatic, the operator "
                      "turns it over), the head is trained from those captures (and rendered views where a part "
                      "model exists: the simulated parts), and fusion is calibrated on held-out captures, never on "
                      "a support view. --live --sim: on the simulated cell, every sim class by default; on hardware "
                      "--config cell.toml --classes NAME:COARSE,... and you put each part on the table when asked. "
                      "A stopped run goes on from the class it stopped at when run again with the same --work.")
    p.add_argument("--live", action="store_true", help="onboard on the cell (teach every class; see above)")
    p.add_argument("--classes", default=None,
                   help="with --live: comma-separated classes; with --sim sim class names (default all 18), on "
                        "hardware NAME:COARSE (e.g. m6_bolt:screw)")
    p.add_argument("--config", type=Path, default=None, help="with --live: cell TOML (required on hardware)")
    p.add_argument("--yes", action="store_true", help="with --live on hardware: answer yes to the preflight's questions")
    benchmark_main = p.get_default("func")
    p.set_defaults(func=lambda args: live_main(args) if args.live else benchmark_main(args))


def live_classes(args: argparse.Namespace):
    """The LiveClass list of --classes (sim names with --sim, NAME:COARSE on hardware)."""
    from cell.onboard_live import LiveClass
    from perception.frames import COARSE_LABELS
    from sim.parts import PROBE_CLASSES, TRAINING_CLASSES, get_part

    if args.sim:
        names = [c.strip() for c in args.classes.split(",")] if args.classes else list(TRAINING_CLASSES + PROBE_CLASSES)
        try:
            return [LiveClass(n, get_part(n).coarse, n) for n in names]
        except KeyError as err:
            raise ValueError(str(err)) from err
    if not args.classes:
        raise ValueError("onboard --live on hardware needs --classes NAME:COARSE,... (e.g. m6_bolt:screw,m6_nut:nut)")
    out = []
    for item in args.classes.split(","):
        name, _, coarse = item.strip().partition(":")
        if coarse not in COARSE_LABELS:
            raise ValueError(f"--classes {item!r}: give NAME:COARSE with COARSE one of {', '.join(COARSE_LABELS)}")
        out.append(LiveClass(name, coarse))
    return out


def live_main(args: argparse.Namespace) -> int:
    import shutil

    from cell.onboard_live import LiveOnboardParams, onboard_live
    from cell.report import write_report
    from cell.teach import TeachParams
    from perception.errors import InventoryError

    if args.out is None:
        print("caliper-cell onboard --live: pass --out DIR for the new inventory", file=sys.stderr)
        return 2
    if args.tiers is not None:
        print("caliper-cell onboard --live: --tiers is for onboarding from benchmark tiers; --live teaches on the cell",
              file=sys.stderr)
        return 2
    try:
        classes = live_classes(args)
    except ValueError as err:
        print(f"caliper-cell onboard --live: {err}", file=sys.stderr)
        return 2
    if args.out.exists() and any(args.out.iterdir()):
        if not args.force:
            print(f"caliper-cell onboard --live: {args.out} exists; pass --force to replace it", file=sys.stderr)
            return 2
        shutil.rmtree(args.out)
    work = args.work or Path("runs") / "onboard_live"
    params = LiveOnboardParams(k=args.k, seed=args.seed)
    if args.quick:
        params = LiveOnboardParams(teach=TeachParams(azimuths=4, elevations_deg=(80.0, 65.0), min_views_per_face=3,
                                                     min_views=4),
                                   holdout_every=3, k=min(args.k, 5), rendered_azimuths=6, rendered_size_px=96,
                                   rendered_per_class=12, episodes=150, seed=args.seed)
    teach = sim_teacher(params, args.config, args.seed) if args.sim else hardware_teacher(params, args.config, args.yes)
    started = time.perf_counter()
    try:
        inv, summary = onboard_live(classes, args.out, work, teach, params, backbone=args.backbone)
    except InventoryError as err:
        print(f"caliper-cell onboard --live: {err}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - started
    print(f"onboard --live: {len(inv.class_names)} classes in {wall / 60:.1f} min (wall) -> {args.out}; work: {work}")
    write_report(args.report, dict(summary, inventory=str(args.out), wall_s=wall))
    return 0


def sim_teacher(params, config_path: Path | None, seed: int):
    """teach(cls, recognizer, captures) on the simulated cell: a fresh table with the part on it."""
    from cell.commands.teach import teach_in_sim

    def teach(cls, recognizer, captures):
        print(f"--- teaching {cls.name} ({cls.coarse})")
        return teach_in_sim(cls.model, cls.name, cls.coarse, recognizer, captures, params.teach,
                            config_path=config_path, seed=seed)
    return teach


def hardware_teacher(params, config_path: Path | None, yes: bool):
    """teach(cls, recognizer, captures) on the real cell: the operator puts the part down first."""
    from cell.commands.teach import teach_on_hardware

    if config_path is None:
        raise SystemExit("caliper-cell onboard --live: on hardware pass --config cell.toml (or --sim)")

    def teach(cls, recognizer, captures):
        if sys.stdin and sys.stdin.isatty():
            input(f"Put ONE {cls.name} ({cls.coarse}) on the empty table under the camera, then press Enter ")
        return teach_on_hardware(config_path, cls.name, cls.coarse, recognizer, captures, params.teach, False, yes)
    return teach
