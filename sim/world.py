"""One MuJoCo world for the cell: arm + wrist D455 + workcell + parts (+ board, + turntable).

`build_world(WorldSpec)` writes the MJCF, compiles it and returns a `SimWorld` that owns the
model, the data, and the renderers. The arm is generated from the shared ArmSpec
(sim/arm_mjcf.py); parts from the inventory data file (sim/parts.py). Physics step 2 ms.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from motion.arm_spec import ArmSpec, load_arm_spec
from motion.transforms import look_at, make_T
from perception.frames import Intrinsics
from sim import d455
from sim.arm_mjcf import ARM_MATERIALS, ArmMJCF, arm_mjcf, servo_ctrl
from sim.mjcf import num, pose_attrs, quat_from_R, vec
from sim.workcell import Lighting, Workcell, workcell_lighting

PHYSICS_DT = 0.002
WRIST_CAMERA = "wrist_cam"
SCENE_CAMERA = "scene_cam"
# MuJoCo cameras look down -z with +y up; the OpenCV optical frame looks down +z with +y down.
R_MJCAM_CV = np.diag([1.0, -1.0, -1.0])


class SceneError(ValueError):
    """A scene that cannot be built as asked (unknown class, too many parts, bad resolution...)."""


@dataclass(frozen=True)
class PartPlacement:
    """One part instance: its class name and its pose T_world_part (part frame, sim/parts.py)."""

    cls: str
    T_world_part: np.ndarray


@dataclass(frozen=True)
class BoardPlacement:
    """A flat textured target: image (uint8 H x W x 3, covering exactly width_m x height_m) and
    T_world_target, the OpenCV board frame (origin at the image's top-left corner, x along image
    columns, y along rows, z into the board)."""

    image: np.ndarray
    width_m: float
    height_m: float
    T_world_target: np.ndarray
    thickness_m: float = 0.004


@dataclass(frozen=True)
class WorldSpec:
    """What to put in the world. `resolution` is the wrist camera's (width, height) in pixels."""

    arm: str = "ur5e"
    with_arm: bool = True
    true_arm: ArmSpec | None = None  # the robot's own (calibrated) kinematics; None = nominal row
    resolution: tuple[int, int] = (640, 360)
    T_world_base: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_flange_cam: np.ndarray = field(default_factory=lambda: d455.TRUE_T_FLANGE_CAM.copy())
    T_flange_tcp: np.ndarray = field(default_factory=lambda: make_T(p=(0.0, 0.0, 0.12)))
    parts: tuple[PartPlacement, ...] = ()
    board: BoardPlacement | None = None
    lighting: Lighting = field(default_factory=workcell_lighting)
    workcell: Workcell = field(default_factory=Workcell)
    extra_bodies: str = ""          # MJCF placed in <worldbody> (e.g. the turntable rig)
    extra_cameras: str = ""         # MJCF cameras placed in <worldbody> (made with camera_xml)
    extra_camera_intrinsics: dict = field(default_factory=dict)   # their intrinsics by name
    scene_camera_resolution: tuple[int, int] = (960, 540)


def _wrist_camera_xml(T_flange_cam: np.ndarray, intr: Intrinsics) -> str:
    hx, hy, hz = (s / 2 for s in d455.HOUSING_SIZE_M)
    return camera_xml(WRIST_CAMERA, T_flange_cam, intr, body_name="wrist_camera",
                      housing=f'<geom name="camera_housing" type="box" size="{num(hx)} {num(hy)} {num(hz)}" '
                              f'pos="{vec(d455.HOUSING_CENTRE_IN_CAM)}" rgba="0.12 0.12 0.13 1" mass="0.45" '
                              f'contype="2" conaffinity="1"/>')


def camera_xml(name: str, T_parent_cam: np.ndarray, intr: Intrinsics, body_name: str | None = None,
               housing: str = "") -> str:
    """A camera whose OpenCV optical frame sits at T_parent_cam, with exactly `intr` (pixels)."""
    # MuJoCo's principal offset is measured from the image centre in its own (y-up) image axes.
    pp_x = (intr.width / 2.0 - 0.5) - intr.cx
    pp_y = (intr.height / 2.0 - 0.5) - intr.cy
    pixel = 1e-5  # nominal sensor pixel pitch (m); only the ratios matter to MuJoCo
    cam = (f'<camera name="{name}" quat="{vec(quat_from_R(R_MJCAM_CV))}" resolution="{intr.width} {intr.height}" '
           f'sensorsize="{num(intr.width * pixel)} {num(intr.height * pixel)}" focalpixel="{num(intr.fx)} {num(intr.fy)}" '
           f'principalpixel="{num(pp_x)} {num(pp_y)}"/>')
    body_name = body_name or f"{name}_body"
    gravcomp = ' gravcomp="1"' if housing else ""
    return f'<body name="{body_name}" {pose_attrs(T_parent_cam)}{gravcomp}>\n{cam}\n{housing}\n</body>'


def _board_xml(board: BoardPlacement) -> tuple[str, str, dict[str, bytes]]:
    import cv2

    ok, png = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(board.image), cv2.COLOR_RGB2BGR))
    if not ok:
        raise SceneError("could not encode the board image as PNG")
    w, h, t = board.width_m, board.height_m, board.thickness_m
    # a quad in the target frame (z into the board), seen from -z; texcoords (u right, v down)
    verts = np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], dtype=float)
    tex = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    faces = np.array([[0, 2, 1], [0, 3, 2]])
    assets = (f'<texture name="board_tex" type="2d" file="board.png"/>\n'
              f'<material name="board_mat" texture="board_tex" specular="0.05" shininess="0.05"/>\n'
              f'<mesh name="board_face" inertia="shell" vertex="{vec(verts)}" texcoord="{vec(tex)}" face="{" ".join(str(int(i)) for i in faces.ravel())}"/>')
    body = (f'<body name="board" {pose_attrs(board.T_world_target)}>\n'
            f'<geom name="board_face" type="mesh" mesh="board_face" material="board_mat" '
            f'contype="0" conaffinity="0"/>\n'
            f'<geom name="board_backing" type="box" pos="{num(w / 2)} {num(h / 2)} {num(t / 2 + 0.0003)}" '
            f'size="{num(w / 2 + 0.01)} {num(h / 2 + 0.01)} {num(t / 2)}" rgba="0.95 0.95 0.95 1" contype="0" conaffinity="0"/>\n'
            f'</body>')
    return assets, body, {"board.png": png.tobytes()}


def world_xml(spec: WorldSpec) -> tuple[str, dict[str, bytes], ArmMJCF | None, dict[str, Intrinsics]]:
    """The MJCF text of `spec`, its in-memory assets, the arm's actuator description and the
    intrinsics of every camera by name."""
    w, h = spec.resolution
    intr = d455.d455_intrinsics(w, h)
    asset_xml, body_xml, act_xml, assets = [spec.workcell.assets_xml(), ARM_MATERIALS], [], "", {}
    arm = None
    if spec.with_arm:
        arm = arm_mjcf(spec.true_arm or load_arm_spec(spec.arm), spec.T_world_base, spec.T_flange_tcp,
                       flange_children=_wrist_camera_xml(spec.T_flange_cam, intr))
        body_xml.append(arm.body)
        act_xml = arm.actuators
    seen_classes = set()
    if spec.parts:
        from sim.parts import get_part, part_mjcf
    for k, placement in enumerate(spec.parts):
        try:
            part = get_part(placement.cls)
        except KeyError as err:
            raise SceneError(str(err.args[0]) if err.args else str(err)) from err
        T = placement.T_world_part
        frag = part_mjcf(part, f"part{k}", T[:3, 3], quat_from_R(T[:3, :3]))
        if placement.cls not in seen_classes:
            asset_xml.append(frag.asset)
            seen_classes.add(placement.cls)
        body_xml.append(frag.body)
    if spec.board is not None:
        b_assets, b_body, b_files = _board_xml(spec.board)
        asset_xml.append(b_assets)
        body_xml.append(b_body)
        assets.update(b_files)
    sw, sh = spec.scene_camera_resolution
    scene_intr = Intrinsics(fx=0.62 * sw, fy=0.62 * sw, cx=(sw - 1) / 2, cy=(sh - 1) / 2, width=sw, height=sh)
    scene_cam = camera_xml(SCENE_CAMERA, look_at(np.array([1.3, -1.55, 1.2]), np.array([-0.05, -0.3, 0.3])),
                           scene_intr)
    offw = max(w, sw, 1280)
    offh = max(h, sh, 720)
    xml = f"""<mujoco model="caliper_cell">
<compiler angle="radian" autolimits="true"/>
<option timestep="{num(PHYSICS_DT)}" integrator="implicitfast" cone="elliptic" impratio="5"/>
<statistic extent="2.0" center="0 -0.3 0.2"/>
<visual><global offwidth="{offw}" offheight="{offh}"/><map znear="0.02" zfar="5"/>
<headlight ambient="{num(spec.lighting.ambient)} {num(spec.lighting.ambient)} {num(spec.lighting.ambient)}" diffuse="0.05 0.05 0.05" specular="0 0 0"/>
<quality shadowsize="4096"/></visual>
<asset>
{chr(10).join(asset_xml)}
</asset>
<worldbody>
{spec.lighting.xml()}
{spec.workcell.body_xml()}
{scene_cam}
{spec.extra_cameras}
{chr(10).join(body_xml)}
{spec.extra_bodies}
</worldbody>
<actuator>
{act_xml}
</actuator>
</mujoco>"""
    cameras = {WRIST_CAMERA: intr, SCENE_CAMERA: scene_intr, **spec.extra_camera_intrinsics}
    return xml, assets, arm, cameras




def _compile(xml: str, assets: dict[str, bytes]) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_string(xml, assets)
    except ValueError as err:
        raise SceneError(f"MuJoCo rejected the generated world: {err}") from err


def _with_home_keyframe(xml: str, model: mujoco.MjModel) -> str:
    """`xml` plus a keyframe `home`: the arm at HOME_Q, everything else at its initial pose."""
    from sim.layout import HOME_Q

    qpos = model.qpos0.copy()
    for i in range(6):
        qpos[model.jnt_qposadr[model.joint(f"joint{i + 1}").id]] = HOME_Q[i]
    key = f'<keyframe><key name="home" qpos="{vec(qpos)}"/></keyframe>\n</mujoco>'
    return xml[: xml.rindex("</mujoco>")] + key


class SimWorld:
    """A compiled cell world: model, data, and rendering of the wrist (or any named) camera."""

    def __init__(self, spec: WorldSpec):
        self.spec = spec
        xml, assets, self.arm_mjcf, self._intrinsics = world_xml(spec)
        self.model = _compile(xml, assets)
        if spec.with_arm:
            xml = _with_home_keyframe(xml, self.model)
            self.model = _compile(xml, assets)
        self.xml = xml
        self.data = mujoco.MjData(self.model)
        self.arm_spec: ArmSpec | None = (spec.true_arm or load_arm_spec(spec.arm)) if spec.with_arm else None
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        m = self.model
        if spec.with_arm:
            self.arm_qpos_adr = np.array([m.jnt_qposadr[m.joint(f"joint{i + 1}").id] for i in range(6)])
            self.arm_dof_adr = np.array([m.jnt_dofadr[m.joint(f"joint{i + 1}").id] for i in range(6)])
            self.arm_act_ids = np.array([m.actuator(n).id for n in self.arm_mjcf.actuator_names])
            self._arm_block = np.ix_(self.arm_dof_adr, self.arm_dof_adr)   # the arm's rows of M
            self._mass_matrix = np.zeros((m.nv, m.nv))                    # filled each control cycle
        self.part_body_ids = np.array([m.body(f"part{k}").id for k in range(len(spec.parts))], dtype=int)
        self.part_geom_ids = np.array([m.geom(f"part{k}_geom").id for k in range(len(spec.parts))], dtype=int)
        self.part_qpos_adr = np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in self.part_body_ids], dtype=int)
        self.part_classes = tuple(p.cls for p in spec.parts)
        mujoco.mj_forward(self.model, self.data)

    # --- arm state ---------------------------------------------------------------------------
    def set_arm_q(self, q: np.ndarray) -> None:
        """Place the arm at joint vector q (rad) at rest, with the servos holding it there."""
        q = np.asarray(q, dtype=float).reshape(6)
        self.data.qpos[self.arm_qpos_adr] = q
        self.data.qvel[self.arm_dof_adr] = 0.0
        self.command_arm(q, np.zeros(6))
        mujoco.mj_forward(self.model, self.data)

    def arm_q(self) -> np.ndarray:
        return self.data.qpos[self.arm_qpos_adr].copy()

    def arm_qd(self) -> np.ndarray:
        return self.data.qvel[self.arm_dof_adr].copy()

    def command_arm(self, q_ref: np.ndarray, qd_ref: np.ndarray, qdd_ref: np.ndarray | None = None) -> None:
        """Set the joint servos' setpoint: position q_ref (rad), velocity qd_ref (rad/s) and, when
        given, acceleration qdd_ref (rad/s^2). With qdd_ref the servo adds the model-based
        feed-forward a UR controller applies: M(q) qdd_ref + Coriolis/centrifugal + joint
        damping at qd_ref (gravity is compensated separately), from the last computed state."""
        self.data.ctrl[self.arm_act_ids] = servo_ctrl(self.arm_mjcf, q_ref, qd_ref)
        ff = np.zeros(6)
        if qdd_ref is not None:
            dofs = self.arm_dof_adr
            mujoco.mj_fullM(self.model, self.data, self._mass_matrix)
            coriolis = self.data.qfrc_bias[dofs] - self.data.qfrc_gravcomp[dofs]
            ff = (self._mass_matrix[self._arm_block] @ np.asarray(qdd_ref, dtype=float) + coriolis
                  + self.model.dof_damping[dofs] * np.asarray(qd_ref, dtype=float))
        self.data.qfrc_applied[self.arm_dof_adr] = ff

    def site_pose(self, name: str) -> np.ndarray:
        """T_world_site of a named site (e.g. 'flange', 'tcp')."""
        s = self.model.site(name).id
        return make_T(self.data.site_xmat[s].reshape(3, 3), self.data.site_xpos[s])

    def T_world_base(self) -> np.ndarray:
        b = self.model.body("base").id
        return make_T(self.data.xmat[b].reshape(3, 3), self.data.xpos[b])

    def camera_pose(self, name: str = WRIST_CAMERA) -> np.ndarray:
        """T_world_cam of a camera in the OpenCV optical convention (+z forward, +y down)."""
        c = self.model.camera(name).id
        R_mj = self.data.cam_xmat[c].reshape(3, 3)
        return make_T(R_mj @ R_MJCAM_CV, self.data.cam_xpos[c])

    def camera_intrinsics(self, name: str = WRIST_CAMERA) -> Intrinsics:
        """The OpenCV intrinsics a camera was built with (pixels)."""
        return self._intrinsics[name]

    def compiled_intrinsics(self, name: str = WRIST_CAMERA) -> Intrinsics:
        """Intrinsics read back from the compiled model (float32 inside MuJoCo); tests compare
        them with `camera_intrinsics` to pin MuJoCo's principal-point convention."""
        c = self.model.camera(name).id
        w, h = (int(v) for v in self.model.cam_resolution[c])
        fx_len, fy_len, px_len, py_len = self.model.cam_intrinsic[c]
        sx, sy = self.model.cam_sensorsize[c]
        fx, fy = fx_len / sx * w, fy_len / sy * h
        px, py = px_len / sx * w, py_len / sy * h
        return Intrinsics(fx=float(fx), fy=float(fy), cx=float((w / 2 - 0.5) - px), cy=float((h / 2 - 0.5) - py),
                          width=w, height=h)

    # --- parts -------------------------------------------------------------------------------
    def part_pose(self, k: int) -> np.ndarray:
        """T_world_part of part instance k (part frame of sim/parts.py)."""
        b = self.part_body_ids[k]
        return make_T(self.data.xmat[b].reshape(3, 3), self.data.xpos[b])

    def set_part_pose(self, k: int, T_world_part: np.ndarray) -> None:
        adr = self.part_qpos_adr[k]
        self.data.qpos[adr:adr + 3] = T_world_part[:3, 3]
        self.data.qpos[adr + 3:adr + 7] = quat_from_R(T_world_part[:3, :3])
        dof = self.model.jnt_dofadr[self.model.body_jntadr[self.part_body_ids[k]]]
        self.data.qvel[dof:dof + 6] = 0.0

    def remove_part(self, k: int) -> None:
        """Take part k off the table (as an operator would): it is parked 10 m away, weightless and
        with its collisions off, so it neither shows in any camera nor touches anything."""
        g = self.part_geom_ids[k]
        self.model.geom_contype[g] = 0
        self.model.geom_conaffinity[g] = 0
        self.model.body_gravcomp[self.part_body_ids[k]] = 1.0
        self.set_part_pose(k, make_T(p=(10.0 + k, 10.0, 2.0)))
        mujoco.mj_forward(self.model, self.data)

    def part_present(self, k: int) -> bool:
        """True while part k lies in the workcell (not taken away)."""
        return bool(np.linalg.norm(self.data.xpos[self.part_body_ids[k]][:2]) < 5.0)

    # --- lights ------------------------------------------------------------------------------
    def set_lighting(self, lighting: Lighting) -> None:
        """Change the lights in place (same number of lights as the world was built with)."""
        if len(lighting.lights) != self.model.nlight:
            raise SceneError(f"the world has {self.model.nlight} lights, got {len(lighting.lights)}")
        for k, lt in enumerate(lighting.lights):
            self.model.light_pos[k] = lt.pos
            d = np.asarray(lt.direction, dtype=float)
            self.model.light_dir[k] = d / np.linalg.norm(d)
            self.model.light_diffuse[k] = lt.diffuse
        self.model.vis.headlight.ambient[:] = lighting.ambient
        mujoco.mj_forward(self.model, self.data)

    # --- physics -----------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        mujoco.mj_step(self.model, self.data, nstep=n)

    # --- rendering ---------------------------------------------------------------------------
    def _renderer(self, width: int, height: int) -> mujoco.Renderer:
        key = (width, height)
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model, height=height, width=width)
        return self._renderers[key]

    def render(self, camera: str = WRIST_CAMERA, depth: bool = True, segmentation: bool = True
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Clean (noise-free) render of a camera: rgb uint8 (H, W, 3), depth float32 metres along
        the optical axis (0 where nothing was hit), and part-instance ids int16 (-1 = not a part)."""
        intr = self.camera_intrinsics(camera)
        r = self._renderer(intr.width, intr.height)
        r.update_scene(self.data, camera=camera)
        rgb = r.render().copy()
        depth_img = seg_img = None
        if depth:
            r.enable_depth_rendering()
            r.update_scene(self.data, camera=camera)
            depth_img = r.render().astype(np.float32)
            r.disable_depth_rendering()
            far = self.model.vis.map.zfar * self.model.stat.extent
            depth_img[depth_img >= 0.999 * far] = 0.0
        if segmentation:
            r.enable_segmentation_rendering()
            r.update_scene(self.data, camera=camera)
            seg = r.render()
            r.disable_segmentation_rendering()
            geom_to_part = np.full(self.model.ngeom + 1, -1, dtype=np.int16)
            geom_to_part[self.part_geom_ids] = np.arange(len(self.part_geom_ids), dtype=np.int16)
            ids, types = seg[..., 0], seg[..., 1]
            is_geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
            seg_img = np.where(is_geom, geom_to_part[np.clip(ids, 0, self.model.ngeom)], -1).astype(np.int16)
        return rgb, depth_img, seg_img

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()


def build_world(spec: WorldSpec) -> SimWorld:
    """Compile `spec` into a SimWorld."""
    return SimWorld(spec)


__all__ = ["BoardPlacement", "PartPlacement", "SceneError", "SimWorld", "WorldSpec", "build_world",
           "camera_xml", "look_at", "PHYSICS_DT", "WRIST_CAMERA", "SCENE_CAMERA"]
