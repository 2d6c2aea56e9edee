"""Every command from the plain install the README's first command makes (`pip install -e .`, no
dev extras): each `--help`, and one real invocation of each command, small. A dependency that only
`[dev]` brings (as `onnx` was, which `onboard` and `eval` need to export the head) fails here, not
on a user's first day. The venv is built once for the module (about a minute)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """run(*args) -> CompletedProcess of `caliper-cell args` from a venv with `pip install -e .`."""
    root = tmp_path_factory.mktemp("plain")
    env_dir = root / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    pip = subprocess.run([str(env_dir / "bin" / "python"), "-m", "pip", "install", "-q", "-e", str(REPO)],
                         capture_output=True, text=True, timeout=900)
    assert pip.returncode == 0, pip.stdout[-2000:] + pip.stderr[-2000:]
    listed = subprocess.run([str(env_dir / "bin" / "python"), "-m", "pip", "list", "--format=json"],
                            capture_output=True, text=True, check=True).stdout
    installed = {p["name"].lower() for p in json.loads(listed)}
    assert not {"pytest", "hypothesis"} & installed, "the plain install must not bring the dev extras"
    script = env_dir / "bin" / "caliper-cell"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}

    def run(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
        return subprocess.run([str(script), *args], cwd=root, env=env, capture_output=True, text=True,
                              timeout=timeout)

    run.root = root
    return run


def _commands() -> list[str]:
    from cell.cli import build_parser

    action = next(a for a in build_parser()._actions if a.dest == "command")
    return sorted(action.choices)


@pytest.mark.parametrize("name", _commands())
def test_every_help_from_the_plain_install(plain, name):
    done = plain(name, "--help", timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"caliper-cell {name}" in done.stdout and len(done.stdout) > 200


def test_every_command_runs_from_the_plain_install(plain, tiny_tiers, tiny_inventory):
    """One small real invocation per command; hardware commands must refuse cleanly (rc 2, a
    message, no traceback) on a machine without the robot or the network."""
    root, tiers = plain.root, str(tiny_tiers[0])

    def ok(*args: str) -> str:
        done = plain(*args)
        assert done.returncode == 0, f"caliper-cell {' '.join(args)}:\n{done.stdout[-2000:]}{done.stderr[-3000:]}"
        return done.stdout

    def refused(*args: str) -> str:
        done = plain(*args)
        assert done.returncode == 2 and "Traceback" not in done.stderr, (args, done.stderr[-3000:])
        return done.stderr

    ran = set()
    ok("config", "--example", "--out", str(root / "cell.toml")); ran.add("config")
    ok("config", "--check", str(root / "cell.toml"))
    ok("sim", "--parts", "nut_a", "--seed", "1", "--runs-dir", str(root / "runs")); ran.add("sim")
    ok("scene", "--parts", "nut_a,screw_h", "--seed", "1", "--resolution", "640x360",
       "--out", str(root / "scene")); ran.add("scene")
    ok("recognize", str(root / "scene"), "--out", str(root / "recognized")); ran.add("recognize")
    ok("tiers", "--quick", "--only", "BV2", "--out", str(root / "tiers"), "--no-progress"); ran.add("tiers")
    ok("onboard", "--tiers", tiers, "--quick", "--k", "3", "--out", str(root / "inventory"),
       "--work", str(root / "work")); ran.add("onboard")
    assert (root / "inventory" / "head.onnx").is_file()            # torch.onnx.export ran
    ok("eval", "--endtoend-only", "--tiers", tiers, "--inventory", str(tiny_inventory.root),
       "--out", str(root / "eval"), "--no-progress"); ran.add("eval")
    ok("enroll", "--inventory", str(root / "inventory"), "--sim", "nut_b", "--views", "2"); ran.add("enroll")
    ok("teach", "--sim", "nut_b", "--inventory", str(root / "taught"), "--azimuths", "6", "--elevations", "80",
       "--faces", "1", "--min-views", "2", "--captures", str(root / "views")); ran.add("teach")
    assert (root / "views" / "contact_sheet.png").is_file()
    ok("capture", "--sim", "--parts", "nut_a", "--seed", "1", "--out", str(root / "captured")); ran.add("capture")
    assert (root / "captured" / "annotations.json").is_file()
    ok("calibrate", "--print-board", str(root / "board.pdf")); ran.add("calibrate")
    ok("sim-controller", "--idle-timeout", "0.5"); ran.add("sim-controller")
    (root / "bare.toml").write_text("[recognition]\n")
    assert "[robot] is missing" in refused("run", "--config", str(root / "bare.toml")); ran.add("run")
    refused("export-dinov2", str(root / "dinov2.onnx")); ran.add("export-dinov2")
    assert ran == set(_commands())
