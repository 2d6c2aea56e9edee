"""The cell's one configuration file (TOML), validated at start with errors that name the line.

A person edits this file, so it speaks millimetres and degrees; `load_config` converts to SI
(metres, radians) and every consumer sees SI only. `EXAMPLE_CONFIG` is the commented starting
file that `caliper-cell config --example` writes. The file is strict: a key or section outside
CONFIG_KEYS, a length that looks like metres or an angle that looks like radians is an error
naming the line; `parse_settings` also keeps every key as resolved in the file's units, which
`caliper-cell config --check` prints.
"""
from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Collection
from dataclasses import dataclass, field
from functools import cached_property
from difflib import get_close_matches
from pathlib import Path

import numpy as np

from cell.camera_mount import DEFAULT_MOUNT_RPY_DEG, DEFAULT_MOUNT_XYZ_MM, mount_from_cad
from cell.layout import (DROP_TCP_MM, DROP_TCP_RPY_DEG, HOME_CAMERA_HEIGHT_MM, HOME_CAMERA_RPY_DEG,
                         PARTS_AREA_CENTRE_MM, PARTS_AREA_SIZE_MM, PREFERRED_DROP_Q_DEG, PREFERRED_HOME_Q_DEG,
                         PoseError, default_home_camera_mm, pose_from_mm_deg, solve_camera_pose,
                         solve_tcp_pose)
from cell.policies import class_policy_names, policy_names, selection_policy

CONTROL_FREQUENCIES_HZ = (125.0, 500.0)   # CB3 and e-Series
# [cycle] mode: stop_and_go (one capture, one part, the drop pose and home each time) or throughput
# (every sure part of one capture in turn, a re-check before each, home = capture = exit pose):
# cell/states.py draws both, bench/bench_cell.py measures both.
CYCLE_MODES = ("stop_and_go", "throughput")
# The second look's camera distance above the part (m): inside the D455's depth range (Min-Z
# 0.52 m at 1280 x 720, sim/d455.py) with the part's height and the depth noise to spare.
SECOND_LOOK_DISTANCE_M = 0.58
SECOND_LOOK_DISTANCE_MM_RANGE = _LOOK_MM = (540.0, 1500.0)
# Every tool point's speed bound (m/s): ISO 10218-1's reduced speed, UR's Recovery-mode TCP limit
# (motion.checks.DEFAULT_MAX_TOOL_SPEED_MPS says why).
DEFAULT_MAX_TOOL_SPEED_MPS = 0.25
MAX_TOOL_SPEED_MM_S_RANGE = (10.0, 1000.0)
# The payload on the flange: a D455 (0.39 kg) on its bracket (~0.11 kg) and the pointer (~0.05 kg);
# centre of gravity in the flange frame (mm), near the camera. Weigh yours and set both.
DEFAULT_PAYLOAD_KG = 0.55
DEFAULT_PAYLOAD_COG_MM = (10.0, -65.0, 33.0)


def spec_payload_kg(spec) -> float:
    """The arm's rated payload (kg) from its row name (ur3e 3, ur5e 5, ur10e 12.5); 20 if unknown."""
    return {"ur3e": 3.0, "ur5e": 5.0, "ur10e": 12.5, "ur16e": 16.0}.get(spec.name, 20.0)


class ConfigError(ValueError):
    """The configuration file is invalid; the message names the file, line and fix."""


@dataclass(frozen=True)
class Obstacle:
    """An axis-aligned box in the base frame: centre and size in metres."""

    name: str
    centre: np.ndarray
    size: np.ndarray


@dataclass(frozen=True)
class CellConfig:
    """Validated configuration, SI units (m, rad, s). Joint vectors have shape (6,)."""

    robot_host: str = "192.168.1.10"
    robot_model: str = "ur5e"
    control_frequency_hz: float = 500.0
    speed_fraction: float = 0.5
    # home (capture) and drop poses in task space, base frame (cell/layout.py); solved per arm
    home_camera_T: np.ndarray = field(       # the camera optical frame at home (4x4, m)
        default_factory=lambda: pose_from_mm_deg(default_home_camera_mm(), HOME_CAMERA_RPY_DEG))
    drop_tcp_T: np.ndarray = field(          # the TCP at the drop pose (4x4, m)
        default_factory=lambda: pose_from_mm_deg(DROP_TCP_MM, DROP_TCP_RPY_DEG))
    home_q_override: np.ndarray | None = None   # [poses] home_deg: joints (rad) instead of the camera pose
    drop_q_override: np.ndarray | None = None   # [poses] drop_deg: joints (rad) instead of the TCP pose
    parts_area_centre_m: np.ndarray = field(default_factory=lambda: np.array(PARTS_AREA_CENTRE_MM) / 1000.0)
    parts_area_size_m: np.ndarray = field(default_factory=lambda: np.array(PARTS_AREA_SIZE_MM) / 1000.0)
    hover_height_m: float = 0.06
    approach_m: float = 0.04
    align_yaw: bool = True
    tcp_offset_m: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.12]))
    robot_serial: str = ""             # the controller's serial (dashboard `get serial number`)
    max_tool_speed_mps: float = DEFAULT_MAX_TOOL_SPEED_MPS   # every tool point (m/s)
    payload_kg: float = DEFAULT_PAYLOAD_KG                    # camera + bracket + pointer
    payload_cog_m: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_PAYLOAD_COG_MM) / 1000.0)
    workspace_min_m: np.ndarray = field(default_factory=lambda: np.array([-0.70, -0.95, 0.005]))
    workspace_max_m: np.ndarray = field(default_factory=lambda: np.array([0.70, 0.30, 1.10]))
    table_z_m: float = 0.0
    obstacles: tuple[Obstacle, ...] = ()
    camera_serial: str = ""
    camera_resolution: tuple[int, int] = (1280, 720)
    camera_fps: int = 30
    camera_mount_design: np.ndarray = field(      # T_flange_cam as designed (CAD), m
        default_factory=lambda: mount_from_cad(DEFAULT_MOUNT_XYZ_MM, DEFAULT_MOUNT_RPY_DEG))
    inventory_dir: str = ""            # "" = the inventory shipped with the package
    calibration_file: str = ""         # "" = the calibration shipped for the simulated cell
    selection_policy: str = "most_confident"
    requested_class: str = ""
    min_margin: float = 0.02
    min_posterior: float = 0.8
    max_size_z: float = 3.0
    max_appearance_gap: float = 0.4
    max_size_joint_z: float = 2.1
    board: dict = field(default_factory=lambda: {"squares_x": 7, "squares_y": 5, "square_mm": 30.0,
                                                 "marker_mm": 22.0, "dictionary": "DICT_5X5_100", "legacy": False})
    capture_retries: int = 3
    state_timeout_s: float = 30.0
    second_look: bool = True            # look again from above a part before reporting it not sure
    second_look_distance_m: float = SECOND_LOOK_DISTANCE_M
    second_look_match_m: float = 0.025  # the part in the second view: within this of the home point (m)
    cycle_mode: str = "stop_and_go"     # CYCLE_MODES
    source: str = "<defaults>"

    @cached_property
    def home_q(self) -> np.ndarray:
        """Home (capture) joints (6,) rad: the override, or `home_camera_T` solved for this arm
        through the CAD camera mount (IK nearest the preferred shape); PoseError if unreachable."""
        if self.home_q_override is not None:
            return np.asarray(self.home_q_override, dtype=float)
        return solve_camera_pose(self.planning_model, self.camera_mount_design, self.home_camera_T,
                                 np.deg2rad(PREFERRED_HOME_Q_DEG), "home")

    @cached_property
    def drop_q(self) -> np.ndarray:
        """Drop joints (6,) rad: the override, or `drop_tcp_T` solved for this arm; PoseError if unreachable."""
        if self.drop_q_override is not None:
            return np.asarray(self.drop_q_override, dtype=float)
        return solve_tcp_pose(self.planning_model, self.drop_tcp_T, np.deg2rad(PREFERRED_DROP_Q_DEG), "drop")

    @property
    def planning_model(self):
        """A new ArmModel: the nominal kinematics of robot_model with the configured TCP (the
        robot's own calibrated kinematics stay on the robot)."""
        from motion.kinematics import ArmModel
        from motion.transforms import make_T

        return ArmModel.from_name(self.robot_model, T_flange_tcp=make_T(p=self.tcp_offset_m))


EXAMPLE_CONFIG = f"""\
# CALIPER cell configuration. Units here are millimetres and degrees (converted to SI on load).
# Check a file with:  caliper-cell config --check cell.toml

[robot]
host = "192.168.1.10"          # the UR controller's IP (robot must be in Remote Control mode)
model = "ur5e"                 # ur3e | ur5e | ur10e (rows of motion/data/arms.toml)
control_frequency_hz = 500     # 500 for e-Series, 125 for CB3
speed_fraction = 0.5           # 0 < f <= 1 of the arm's joint speed/acceleration limits
tcp_offset_mm = [0.0, 0.0, 120.0]   # flange -> TCP (pointer tip), flange frame; set the same TCP on the pendant
serial = ""                    # the controller's serial (pendant: About; dashboard `get serial number`); required on hardware
max_tool_speed_mm_s = {DEFAULT_MAX_TOOL_SPEED_MPS * 1000:.1f}   # every tool point (flange, pointer tip, camera): ISO 10218-1 reduced speed
payload_kg = {DEFAULT_PAYLOAD_KG}              # camera + bracket + pointer; set the same payload on the pendant
payload_cog_mm = {list(DEFAULT_PAYLOAD_COG_MM)}   # its centre of gravity, flange frame

[poses]
# Poses over the table (base frame), solved for the robot model by IK (`config --check` prints the joints)
home_camera_mm = {list(default_home_camera_mm())}   # capture pose: the camera's optical centre ({HOME_CAMERA_HEIGHT_MM:.0f} mm over the parts area)
home_camera_rpy_deg = {list(HOME_CAMERA_RPY_DEG)}    # ... looking straight down, image x along base +x
drop_tcp_mm = {list(DROP_TCP_MM)}   # where the TCP goes after pointing
drop_tcp_rpy_deg = {list(DROP_TCP_RPY_DEG)}      # ... tool pointing down
# home_deg = {list(PREFERRED_HOME_Q_DEG)}   # joint angles instead of home_camera_* (no solve)
# drop_deg = {list(PREFERRED_DROP_Q_DEG)}   # joint angles instead of drop_tcp_*
hover_height_mm = 60.0         # TCP height above the part's top when pointing
approach_mm = 40.0             # last straight-line stretch down to the hover point
align_yaw = true               # turn the tool about z to the part's major axis

[workspace]                    # the TCP must stay inside this box (base frame, mm)
min_mm = [-700.0, -950.0, 5.0]
max_mm = [700.0, 300.0, 1100.0]
table_z_mm = 0.0               # table top height in the base frame
parts_area_centre_mm = {list(PARTS_AREA_CENTRE_MM)}   # where the parts lie (base frame x, y)
parts_area_size_mm = {list(PARTS_AREA_SIZE_MM)}     # ... its extent, inside the camera's view from home

# [[obstacles]]                # boxes the arm, camera and TCP must not touch (base frame, mm)
# name = "fixture"
# centre_mm = [400.0, -300.0, 50.0]
# size_mm = [100.0, 100.0, 100.0]

[camera]
serial = ""                    # RealSense serial; "" = the first D455 found
resolution = [1280, 720]
fps = 30
# The mount as designed (CAD): flange -> camera optical frame (OpenCV: z forward, y down), in the
# flange frame. Calibration aims its views and checks collisions with it, then measures the true one.
mount_xyz_mm = {list(DEFAULT_MOUNT_XYZ_MM)}
mount_rpy_deg = {list(DEFAULT_MOUNT_RPY_DEG)}    # R = Rz(yaw) @ Ry(pitch) @ Rx(roll), fixed axes (URDF rpy)

[recognition]
inventory_dir = ""             # "" = the inventory shipped with the package
calibration_file = ""          # hand-eye calibration (caliper-cell calibrate); "" = the shipped sim calibration of the robot model
selection_policy = "most_confident"   # {' | '.join(policy_names())}
requested_class = ""           # with {' or '.join(class_policy_names())}, e.g. "nut_b"
min_margin = 0.02              # refuse to point when the fused score margin is below this
min_posterior = 0.8            # ... or when the top class's softmax posterior is below this
max_size_z = 3.0               # ... or when the measured size is this many sigma off the class profile
max_appearance_gap = 0.4       # ... or when it looks like another class by more than this (size overruled it)
max_size_joint_z = 2.1         # ... or when its size is this many sigma off the class over both extents together

[board]                        # the ChArUco calibration board (caliper-cell calibrate --print-board)
squares_x = 7
squares_y = 5
square_mm = 30.0
marker_mm = 22.0
dictionary = "DICT_5X5_100"
legacy = false                 # true for boards printed by OpenCV < 4.6 tools

[cycle]
capture_retries = 3            # captures tried before a camera fault
state_timeout_s = 30.0         # any state running longer than this faults the cycle
second_look = true             # a part the cell is not sure of gets a view centred over it first
second_look_distance_mm = {SECOND_LOOK_DISTANCE_M * 1000:.1f}   # camera above the part, {_LOOK_MM[0]:.0f}-{_LOOK_MM[1]:.0f} (D455 Min-Z 520)
second_look_match_mm = 25.0    # the part in the second view lies within this of the home view's point
mode = "stop_and_go"           # stop_and_go: capture, point, drop, home for each part | throughput: every sure part of one capture in turn, each re-checked first
"""


# Every key each section may hold, in the order `config --check` prints them. parse_config reads
# exactly these (the reader refuses to read any other), and any other key in a file is an error.
CONFIG_KEYS: dict[str, tuple[str, ...]] = {
    "robot": ("host", "model", "control_frequency_hz", "speed_fraction", "tcp_offset_mm", "serial",
              "max_tool_speed_mm_s", "payload_kg", "payload_cog_mm"),
    "poses": ("home_camera_mm", "home_camera_rpy_deg", "drop_tcp_mm", "drop_tcp_rpy_deg", "home_deg", "drop_deg",
              "hover_height_mm", "approach_mm", "align_yaw"),
    "workspace": ("min_mm", "max_mm", "table_z_mm", "parts_area_centre_mm", "parts_area_size_mm"),
    "obstacles": ("name", "centre_mm", "size_mm"),
    "camera": ("serial", "resolution", "fps", "mount_xyz_mm", "mount_rpy_deg"),
    "recognition": ("inventory_dir", "calibration_file", "selection_policy", "requested_class", "min_margin",
                    "min_posterior", "max_size_z", "max_appearance_gap", "max_size_joint_z"),
    "board": ("squares_x", "squares_y", "square_mm", "marker_mm", "dictionary", "legacy"),
    "cycle": ("capture_retries", "state_timeout_s", "second_look", "second_look_distance_mm",
              "second_look_match_mm", "mode"),
}
ARRAY_SECTIONS = ("obstacles",)          # written as [[obstacles]] tables, each with CONFIG_KEYS' keys
# The sections a hardware run needs from the file, and what their defaults (the simulated cell's) would do
HARDWARE_SECTIONS: dict[str, str] = {
    "robot": "the example's IP (192.168.1.10), model, TCP and payload would be used",
    "poses": "the default home (camera 650 mm over the default parts area) and drop poses would be used",
    "workspace": "the simulated cell's workspace box and table height would be used",
    "camera": "the first D455 found and the shipped bracket's CAD mount would be used",
}


def _did_you_mean(name: str, candidates, form: str = "{}") -> str:
    """'; did you mean X?' for the closest candidate (difflib), written with `form`, or ''."""
    close = get_close_matches(name, list(candidates), n=1)
    return f"; did you mean {form.format(close[0])}?" if close else ""


def check_class_name(name: str, class_names: list[str], where: str) -> None:
    """Refuse a class name that is not one of the inventory's `class_names`; the message starts
    with `where` (a file:line or a command-line option) and names the closest valid classes."""
    if name in class_names:
        return
    close = get_close_matches(name, class_names, n=3)
    hint = f"did you mean {' or '.join(close)}? " if close else ""
    raise ConfigError(f"{where}: class {name!r} is not in the inventory; {hint}"
                      f"its classes: {', '.join(class_names) or '(none)'}")


_HEADER = re.compile(r"^\[\[?\s*([^\]]+?)\s*\]\]?")


def _line_of(text: str, section: str, key: str, index: int = 0) -> int | None:
    """1-based line of `key = ...` inside `[section]` of a TOML text (the index-th `[[section]]`
    of an array of tables; section "" = above every header), or None if not found."""
    current, seen = "", 0 if section == "" else -1
    for n, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        m = _HEADER.match(stripped)
        if m:
            current = m.group(1)
            seen += current == section
            continue
        if current == section and seen == index and re.match(rf"^{re.escape(key)}\s*=", stripped):
            return n
    return None


def _header_line(text: str, section: str) -> int | None:
    """1-based line of the first `[section]` / `[[section]]` header (None if not found)."""
    for n, line in enumerate(text.splitlines(), start=1):
        m = _HEADER.match(line.strip())
        if m and m.group(1) == section:
            return n
    return None


def _at(path: str, line: int | None) -> str:
    return f"{path}:{line}" if line else path


def where_in_file(path: str | Path, section: str, key: str) -> str:
    """'path:line' of `key` in `[section]` of the file at `path`, or 'path [section]' when absent."""
    line = _line_of(Path(path).read_text(), section, key) if Path(path).is_file() else None
    return f"{path}:{line}" if line else f"{path} [{section}]"


def _refuse_unknown(path: str, text: str, data: dict) -> None:
    """Raise ConfigError at the first section or key CONFIG_KEYS does not know, naming its line
    and the closest valid name."""
    for name, value in data.items():
        if name not in CONFIG_KEYS:
            owners = [s for s, keys in CONFIG_KEYS.items() if name in keys]
            if owners and not isinstance(value, (dict, list)):
                raise ConfigError(f"{_at(path, _line_of(text, '', name))}: `{name}` is outside any section; "
                                  f"it belongs in [{owners[0]}]")
            raise ConfigError(f"{_at(path, _header_line(text, name))}: unknown section [{name}]"
                              f"{_did_you_mean(name, CONFIG_KEYS, '[{}]')}; known sections: {', '.join(CONFIG_KEYS)}")
        tables = value if name in ARRAY_SECTIONS and isinstance(value, list) else [value]
        for index, table in enumerate(tables):
            for key in table if isinstance(table, dict) else ():
                if key in CONFIG_KEYS[name]:
                    continue
                owners = [s for s, keys in CONFIG_KEYS.items() if key in keys]
                hint = _did_you_mean(key, CONFIG_KEYS[name]) or (f"; it belongs in [{owners[0]}]" if owners else "")
                raise ConfigError(f"{_at(path, _line_of(text, name, key, index))}: unknown key `{key}` in "
                                  f"[{name}]{hint} (its keys: {', '.join(CONFIG_KEYS[name])})")


@dataclass(frozen=True)
class Setting:
    """One key as resolved: its value in the file's units (mm, deg, mm/s) and whether the file
    left it to the default. `index` is the [[obstacles]] table's position (None elsewhere)."""

    section: str
    key: str
    value: object
    default: bool
    index: int | None = None


def _toml_value(value) -> str:
    """A TOML literal for a resolved value (floats to 12 significant digits)."""
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    text = f"{float(value):.12g}"
    return text if any(c in text for c in ".e") else text + ".0"


@dataclass(frozen=True)
class ParsedConfig:
    """A validated file: the SI CellConfig, every key as resolved in the file's units, and the
    sections the file has."""

    config: CellConfig
    settings: tuple[Setting, ...]
    sections: frozenset[str]

    def missing(self, required: Collection[str]) -> list[str]:
        """The sections of `required` that the file lacks, in CONFIG_KEYS order."""
        return [s for s in CONFIG_KEYS if s in required and s not in self.sections]

    def to_toml(self) -> str:
        """The resolved configuration as TOML in the file's units, section by section, with the
        values the file left to their defaults marked `# default`; it parses back to the same config."""
        lines = [f"# {self.config.source} as resolved: the file's units (mm, deg, mm/s); "
                 "`# default` = not in the file"]
        table = None
        for s in self.settings:
            if (s.section, s.index) != table:
                table = s.section, s.index
                absent = "" if s.section in self.sections else "   # not in the file: defaults"
                lines += ["", f"[[{s.section}]]" if s.index is not None else f"[{s.section}]{absent}"]
            row = f"{s.key} = {_toml_value(s.value)}"
            lines.append(f"{row:<40s} # default" if s.default else row)
        return "\n".join(lines) + "\n"


class _Reader:
    """Typed access to the TOML tables with errors that point at the line; it records every key
    it reads (value in the file's units, default or not) for ParsedConfig.settings."""

    def __init__(self, path: str, text: str, data: dict):
        self.path, self.text, self.data = path, text, data
        self.read: dict[tuple[str, str, int | None], Setting] = {}

    def table(self, section: str, index: int | None) -> dict:
        table = self.data.get(section, {}) if index is None else self.data[section][index]
        if not isinstance(table, dict):
            raise ConfigError(f"{_at(self.path, _header_line(self.text, section))}: [{section}] must be a table")
        return table

    def fail(self, section: str, key: str, msg: str, index: int | None = None) -> ConfigError:
        line = _line_of(self.text, section, key, index or 0)
        where = f"{self.path}:{line}" if line else f"{self.path} [{section}] (`{key}` not set: its default)"
        return ConfigError(f"{where}: `{key}` {msg}")

    def get(self, section: str, key: str, default, index: int | None = None):
        if key not in CONFIG_KEYS[section]:
            raise KeyError(f"parse_config reads [{section}] {key}, which CONFIG_KEYS lacks")
        table = self.table(section, index)
        value = table.get(key, default)
        self.read[section, key, index] = Setting(section, key, value, key not in table, index)
        return value

    def number(self, section: str, key: str, default: float, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False, index: int | None = None) -> float:
        v = self.get(section, key, default, index)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise self.fail(section, key, f"must be a finite number, got {v!r}", index)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.fail(section, key, f"must be {'>' if lo_open else '>='} {lo}, got {v}", index)
        if hi is not None and v > hi:
            raise self.fail(section, key, f"must be <= {hi}, got {v}", index)
        return float(v)

    def integer(self, section: str, key: str, default: int, lo: int, hi: int) -> int:
        v = self.number(section, key, default, lo, hi)
        if v != int(v):
            raise self.fail(section, key, f"must be a whole number, got {v:g}")
        return int(v)

    def length_mm(self, section: str, key: str, default: float, lo: float, hi: float,
                  index: int | None = None) -> float:
        """A length in mm within [lo, hi]; a nonzero value under 1 mm is taken for metres."""
        v = self.number(section, key, default, index=index)
        if 0.0 < abs(v) < 1.0:
            raise self.fail(section, key, f"= {v:g} looks like metres; the values are millimetres "
                                          f"(write {v * 1000:g} for {v:g} m)", index)
        if not lo <= v <= hi:
            raise self.fail(section, key, f"must be {lo:g} to {hi:g} mm, got {v:g}", index)
        return v

    def boolean(self, section: str, key: str, default: bool) -> bool:
        v = self.get(section, key, default)
        if not isinstance(v, bool):
            raise self.fail(section, key, f"must be true or false, got {v!r}")
        return v

    def vector(self, section: str, key: str, default, n: int, index: int | None = None) -> np.ndarray:
        v = self.get(section, key, default, index)
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v)):
            raise self.fail(section, key, f"must be a list of {n} finite numbers, got {v!r}", index)
        return np.asarray(v, dtype=float)

    def offset_mm(self, section: str, key: str, default, what: str, lo_mm: float, hi_mm: float = 500.0) -> np.ndarray:
        """A flange-frame offset (mm) whose length is within [lo_mm, hi_mm]; under 1 mm (nonzero)
        is taken for metres."""
        v = self.vector(section, key, default, 3)
        norm = float(np.linalg.norm(v))
        if 0.0 < norm < 1.0:
            raise self.fail(section, key, f"{what} {norm:.3g} mm from the flange centre: looks like metres; the "
                                          f"values are millimetres in the flange frame (write {_toml_value(v * 1000)})")
        if not lo_mm <= norm <= hi_mm:
            raise self.fail(section, key, f"{what} {norm:.3g} mm from the flange centre (expected {lo_mm:g}-"
                                          f"{hi_mm:g} mm); the values are millimetres in the flange frame")
        return v

    def joints_deg(self, section: str, key: str, default) -> np.ndarray:
        """Six joint angles (deg); all within +-2 pi with one nonzero is taken for radians."""
        q = self.vector(section, key, default, 6)
        if np.all(np.abs(q) <= 2 * np.pi) and np.any(q != 0):
            raise self.fail(section, key, f"= {_toml_value(q)} looks like radians (every joint within +-6.3); the "
                                          f"values are degrees (write {_toml_value(np.round(np.rad2deg(q), 2))})")
        return q

    def rpy_deg(self, section: str, key: str, default) -> np.ndarray:
        """Roll-pitch-yaw (deg). Radians are recognised by what a bracket's angles usually hold, a
        quarter or half turn: all within +-(pi + 0.01) and one within 0.01 of +-pi/2 or +-pi
        (small trims in degrees, such as [0, 1.5, 0], are left alone)."""
        v = self.vector(section, key, default, 3)
        turns = np.abs(np.abs(v)[:, None] - np.array([np.pi / 2, np.pi])[None, :]).min(axis=1)
        if np.all(np.abs(v) <= np.pi + 0.01) and np.any(turns <= 0.01):
            raise self.fail(section, key, f"= {_toml_value(v)} looks like radians; the values are degrees "
                                          f"(write {_toml_value(np.round(np.rad2deg(v), 2))})")
        return v

    def string(self, section: str, key: str, default: str, choices: tuple[str, ...] | None = None,
               index: int | None = None) -> str:
        v = self.get(section, key, default, index)
        if not isinstance(v, str):
            raise self.fail(section, key, f"must be a string, got {v!r}", index)
        if choices and v not in choices:
            raise self.fail(section, key, f"must be one of {', '.join(choices)}; got {v!r}", index)
        return v


def _workspace(r: _Reader, spec) -> tuple[np.ndarray, np.ndarray, float]:
    """The workspace box (m) and table height (m), refused when they look like metres or exceed
    twice the arm's reach."""
    d = CellConfig()
    lo = r.vector("workspace", "min_mm", list(d.workspace_min_m * 1000), 3)
    hi = r.vector("workspace", "max_mm", list(d.workspace_max_m * 1000), 3)
    reach_mm = spec.reach_m * 1000
    if np.all(np.abs(np.r_[lo, hi]) < 5.0):
        raise r.fail("workspace", "max_mm", f"and min_mm span {_toml_value(hi - lo)} mm: looks like metres; the "
                                            f"values are millimetres (write {_toml_value(hi * 1000)})")
    if np.any(lo >= hi):
        raise r.fail("workspace", "max_mm", "must be larger than min_mm on every axis")
    extent = hi - lo
    if np.any(extent < 100.0):
        axis = "xyz"[int(np.argmin(extent))]
        raise r.fail("workspace", "max_mm", f"and min_mm make a box only {extent.min():g} mm along {axis} "
                                            "(expected at least 100 mm); the values are millimetres")
    if np.any(extent > 2 * reach_mm) or np.any(np.abs(np.r_[lo, hi]) > 2 * reach_mm):
        raise r.fail("workspace", "max_mm", f"and min_mm reach beyond twice the {spec.name}'s reach "
                                            f"({reach_mm:g} mm); the values are millimetres in the base frame")
    table_mm = r.length_mm("workspace", "table_z_mm", d.table_z_m * 1000, -reach_mm, reach_mm)
    return lo / 1000, hi / 1000, table_mm / 1000


def _parts_area(r: _Reader) -> tuple[np.ndarray, np.ndarray]:
    """Where the parts lie: the area's centre (x, y) and size (mm), base frame."""
    centre = r.vector("workspace", "parts_area_centre_mm", list(PARTS_AREA_CENTRE_MM), 2)
    size = r.vector("workspace", "parts_area_size_mm", list(PARTS_AREA_SIZE_MM), 2)
    if np.all(np.abs(centre) < 5.0) and np.any(centre != 0):
        raise r.fail("workspace", "parts_area_centre_mm", f"= {_toml_value(centre)} looks like metres; the values "
                                                          f"are millimetres (write {_toml_value(centre * 1000)})")
    if np.any(size < 20.0) or np.any(size > 2000.0):
        raise r.fail("workspace", "parts_area_size_mm", f"must be 20-2000 mm per side, got {_toml_value(size)}")
    return centre, size


def _pose_settings(r: _Reader, spec, area_centre_mm: np.ndarray, table_z_mm: float) -> dict:
    """The home and drop poses as CellConfig fields: each a task-space pose (mm, deg) or, when the
    file gives `home_deg` / `drop_deg`, joint angles; both for one pose is an error. The default
    home looks down from 650 mm over the parts area's centre on the table."""
    out = {}
    for name, pos_key, rpy_key, joints_key, pos_default, rpy_default in (
            ("home", "home_camera_mm", "home_camera_rpy_deg", "home_deg",
             default_home_camera_mm(area_centre_mm, table_z_mm), HOME_CAMERA_RPY_DEG),
            ("drop", "drop_tcp_mm", "drop_tcp_rpy_deg", "drop_deg", DROP_TCP_MM, DROP_TCP_RPY_DEG)):
        poses = r.table("poses", None)
        if joints_key in poses:
            both = [k for k in (pos_key, rpy_key) if k in poses]
            if both:
                raise r.fail("poses", joints_key, f"and `{both[0]}` both give the {name} pose; keep one (joint "
                                                  "angles skip the solve for the arm)")
            q = np.deg2rad(r.joints_deg("poses", joints_key, None))
            if not spec.within_limits(q):
                raise r.fail("poses", joints_key, f"is outside the {spec.name} joint limits")
            out[f"{name}_q_override"] = q
            continue
        xyz = r.vector("poses", pos_key, list(pos_default), 3)
        if np.all(np.abs(xyz) < 5.0) and np.any(xyz != 0):
            raise r.fail("poses", pos_key, f"= {_toml_value(xyz)} looks like metres; the values are millimetres in "
                                           f"the base frame (write {_toml_value(xyz * 1000)})")
        field_name = "home_camera_T" if name == "home" else "drop_tcp_T"
        out[field_name] = pose_from_mm_deg(xyz, r.rpy_deg("poses", rpy_key, list(rpy_default)))
    return out


def _check_poses(r: _Reader, config: CellConfig) -> None:
    """Solve home and drop for the configured arm and run the cell's checks on them (the TCP in
    the workspace box, no body within the clearance of the table, obstacles or the arm itself);
    a refusal names the key that gives the pose."""
    from cell.layout import check_pose
    from cell.safety import plan_checker

    checker = plan_checker(config, config.planning_model, config.camera_mount_design)
    for name, keys in (("home", ("home_deg", "home_camera_mm")), ("drop", ("drop_deg", "drop_tcp_mm"))):
        key = next((k for k in keys if k in r.table("poses", None)), keys[1])
        try:
            check_pose(checker, getattr(config, f"{name}_q"), name)
        except PoseError as err:
            raise r.fail("poses", key, f"is refused: {err}") from err


def _obstacles(r: _Reader, spec) -> tuple[Obstacle, ...]:
    """The [[obstacles]] boxes (m), refused when their sizes look like metres or they lie beyond
    twice the arm's reach."""
    raw = r.data.get("obstacles", [])
    if not isinstance(raw, list):
        raise ConfigError(f"{_at(r.path, _header_line(r.text, 'obstacles'))}: obstacles must be written as "
                          "[[obstacles]] tables")
    reach_mm = spec.reach_m * 1000
    obstacles = []
    for k in range(len(raw)):
        name = r.string("obstacles", "name", f"obstacle{k}", index=k)
        centre = r.vector("obstacles", "centre_mm", None, 3, index=k)
        size = r.vector("obstacles", "size_mm", None, 3, index=k)
        if np.any(size <= 0):
            raise r.fail("obstacles", "size_mm", "must be positive on every axis", k)
        if np.all(size < 5.0):
            raise r.fail("obstacles", "size_mm", f"= {_toml_value(size)} looks like metres; the values are "
                                                 f"millimetres (write {_toml_value(size * 1000)})", k)
        if np.any(np.abs(centre) > 2 * reach_mm):
            raise r.fail("obstacles", "centre_mm", f"lies beyond twice the {spec.name}'s reach ({reach_mm:g} mm); "
                                                   "the values are millimetres in the base frame", k)
        obstacles.append(Obstacle(name, centre / 1000, size / 1000))
    return tuple(obstacles)


def _board(r: _Reader) -> dict:
    """The [board] table in its file form (square_mm, marker_mm), checked by calib's BoardSpec."""
    from calib.target import BoardSpec

    d = CellConfig().board
    board = {"squares_x": r.integer("board", "squares_x", d["squares_x"], 3, 100),
             "squares_y": r.integer("board", "squares_y", d["squares_y"], 3, 100),
             "square_mm": r.length_mm("board", "square_mm", d["square_mm"], 5.0, 300.0),
             "marker_mm": r.length_mm("board", "marker_mm", d["marker_mm"], 2.0, 300.0),
             "dictionary": r.string("board", "dictionary", d["dictionary"]),
             "legacy": r.boolean("board", "legacy", d["legacy"])}
    try:
        BoardSpec.from_dict(board)
    except ValueError as err:
        line = _line_of(r.text, "board", next(iter(r.data.get("board", {"x": 0}))))
        raise ConfigError(f"{_at(r.path, line)} [board]: {err}") from err
    return board


def parse_settings(text: str, path: str = "<string>") -> ParsedConfig:
    """Validate a TOML text: the SI CellConfig with every key as resolved in the file's units."""
    from motion.arm_spec import available_arms, load_arm_spec

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from err
    _refuse_unknown(path, text, data)
    r = _Reader(path, text, data)
    d = CellConfig()
    host = r.string("robot", "host", d.robot_host)
    model = r.string("robot", "model", d.robot_model, tuple(available_arms()))
    spec = load_arm_spec(model)
    freq = r.number("robot", "control_frequency_hz", d.control_frequency_hz)
    if freq not in CONTROL_FREQUENCIES_HZ:
        raise r.fail("robot", "control_frequency_hz", "must be 500 (e-Series) or 125 (CB3)")
    speed_fraction = r.number("robot", "speed_fraction", d.speed_fraction, 0.0, 1.0, lo_open=True)
    tcp_mm = r.offset_mm("robot", "tcp_offset_mm", list(d.tcp_offset_m * 1000), "puts the TCP", 1.0)
    serial = r.string("robot", "serial", d.robot_serial).strip()
    speed_mm_s = r.number("robot", "max_tool_speed_mm_s", d.max_tool_speed_mps * 1000)
    lo, hi = MAX_TOOL_SPEED_MM_S_RANGE
    if not lo <= speed_mm_s <= hi:
        raise r.fail("robot", "max_tool_speed_mm_s",
                     f"must be {lo:.0f}-{hi:.0f} mm/s, got {speed_mm_s:g}; {DEFAULT_MAX_TOOL_SPEED_MPS * 1000:.0f} "
                     "(ISO 10218-1 reduced speed) is the default next to a person; more needs a risk assessment")
    payload_kg = r.number("robot", "payload_kg", d.payload_kg, 0.0, spec_payload_kg(spec))
    payload_cog_mm = r.offset_mm("robot", "payload_cog_mm", list(DEFAULT_PAYLOAD_COG_MM),
                                 "puts the payload's centre of gravity", 0.0)
    hover_mm = r.length_mm("poses", "hover_height_mm", d.hover_height_m * 1000, 10.0, 500.0)
    approach_mm = r.length_mm("poses", "approach_mm", d.approach_m * 1000, 0.0, 200.0)
    align_yaw = r.boolean("poses", "align_yaw", d.align_yaw)
    ws_min, ws_max, table_z = _workspace(r, spec)
    area_centre_mm, area_size_mm = _parts_area(r)
    poses = _pose_settings(r, spec, area_centre_mm, table_z * 1000)
    obstacles = _obstacles(r, spec)
    camera_serial = r.string("camera", "serial", d.camera_serial)
    resolution = r.vector("camera", "resolution", list(d.camera_resolution), 2)
    if np.any(resolution <= 0) or np.any(resolution != np.round(resolution)):
        raw = r.get("camera", "resolution", None)
        raise r.fail("camera", "resolution", f"must be two positive integers (e.g. [1280, 720]), got {raw}")
    fps = r.integer("camera", "fps", d.camera_fps, 1, 90)
    mount_xyz_mm = r.offset_mm("camera", "mount_xyz_mm", list(DEFAULT_MOUNT_XYZ_MM), "puts the camera", 1.0)
    mount = mount_from_cad(mount_xyz_mm, r.rpy_deg("camera", "mount_rpy_deg", list(DEFAULT_MOUNT_RPY_DEG)))
    inventory_dir = r.string("recognition", "inventory_dir", d.inventory_dir)
    calibration_file = r.string("recognition", "calibration_file", d.calibration_file)
    policy = r.string("recognition", "selection_policy", d.selection_policy, policy_names())
    requested = r.string("recognition", "requested_class", d.requested_class)
    if selection_policy(policy).needs_class and not requested:
        raise r.fail("recognition", "requested_class", f'is required with selection_policy = "{policy}"')
    if requested and not selection_policy(policy).needs_class:
        takes = " or ".join(f'"{p}"' for p in class_policy_names())
        raise r.fail("recognition", "requested_class", f'= {requested!r} would be ignored: selection_policy is '
                                                       f'{policy!r}; set selection_policy = {takes} or '
                                                       'requested_class = ""')
    recognition = {key: r.number("recognition", key, getattr(d, key), lo, hi) for key, lo, hi in (
        ("min_margin", 0.0, 1.0), ("min_posterior", 0.0, 1.0), ("max_size_z", 0.5, 100.0),
        ("max_appearance_gap", 0.0, 2.0), ("max_size_joint_z", 0.5, 100.0))}
    board = _board(r)
    capture_retries = r.integer("cycle", "capture_retries", d.capture_retries, 1, 20)
    state_timeout_s = r.number("cycle", "state_timeout_s", d.state_timeout_s, 1.0, 3600.0)
    second_look = r.boolean("cycle", "second_look", d.second_look)
    look_mm = r.number("cycle", "second_look_distance_mm", d.second_look_distance_m * 1000)
    lo, hi = SECOND_LOOK_DISTANCE_MM_RANGE
    if not lo <= look_mm <= hi:
        raise r.fail("cycle", "second_look_distance_mm",
                     f"must be {lo:.0f}-{hi:.0f} mm, got {look_mm:g}: the D455 gives no depth nearer than its "
                     f"Min-Z (520 mm), and the part's top stands above the table; {SECOND_LOOK_DISTANCE_M * 1000:.0f} "
                     "is the default")
    match_mm = r.length_mm("cycle", "second_look_match_mm", d.second_look_match_m * 1000, 2.0, 100.0)
    cycle_mode = r.string("cycle", "mode", d.cycle_mode, CYCLE_MODES)
    config = CellConfig(
        robot_host=host, robot_serial=serial, max_tool_speed_mps=speed_mm_s / 1000,
        payload_kg=payload_kg, payload_cog_m=payload_cog_mm / 1000,
        robot_model=model, control_frequency_hz=freq, speed_fraction=speed_fraction,
        tcp_offset_m=tcp_mm / 1000, **poses,
        parts_area_centre_m=area_centre_mm / 1000, parts_area_size_m=area_size_mm / 1000,
        hover_height_m=hover_mm / 1000, approach_m=approach_mm / 1000, align_yaw=align_yaw,
        workspace_min_m=ws_min, workspace_max_m=ws_max, table_z_m=table_z, obstacles=obstacles,
        camera_serial=camera_serial, camera_resolution=(int(resolution[0]), int(resolution[1])),
        camera_fps=fps, camera_mount_design=mount,
        inventory_dir=inventory_dir, calibration_file=calibration_file,
        selection_policy=policy, requested_class=requested, **recognition,
        board=board, capture_retries=capture_retries, state_timeout_s=state_timeout_s,
        second_look=second_look, second_look_distance_m=look_mm / 1000, second_look_match_m=match_mm / 1000,
        cycle_mode=cycle_mode, source=path,
    )
    _check_poses(r, config)
    order = {s: n for n, s in enumerate(CONFIG_KEYS)}
    settings = sorted(r.read.values(), key=lambda s: (order[s.section], -1 if s.index is None else s.index,
                                                      CONFIG_KEYS[s.section].index(s.key)))
    return ParsedConfig(config, tuple(settings), frozenset(data))


def parse_config(text: str, path: str = "<string>") -> CellConfig:
    """Validate a TOML text and return the SI CellConfig."""
    return parse_settings(text, path).config


def read_settings(path: str | Path) -> ParsedConfig:
    """Read and validate the configuration file at `path` (see parse_settings)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such configuration file; write a starting one with "
                          f"`caliper-cell config --example --out {p}`")
    return parse_settings(p.read_text(), str(p))


def missing_section_message(section: str) -> str:
    """What a missing hardware section means and how to fix it."""
    return f"[{section}] is missing: {HARDWARE_SECTIONS[section]}; copy it from `caliper-cell config --example`"


def load_config(path: str | Path, require: Collection[str] = ()) -> CellConfig:
    """Read and validate the cell configuration file at `path`; the sections in `require`
    (e.g. HARDWARE_SECTIONS for a hardware run) must be in the file."""
    parsed = read_settings(path)
    missing = parsed.missing(require)
    if missing:
        raise ConfigError("\n".join(f"{path}: {missing_section_message(s)}" for s in missing))
    return parsed.config
