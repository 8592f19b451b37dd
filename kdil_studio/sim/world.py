"""The MuJoCo world that stands in for the real robot: table, floating gripper, objects.

Frames: MuJoCo world == robot base frame, metres, table top at z = 0, gravity -z.

Gripper: a 6-DoF floating parallel-jaw gripper (Robotiq 2F-85-like, 0–85 mm opening).
Its body frame is the tool centre point (TCP): z is the approach direction (palm to
fingertips), the fingers slide along ±y, and the fingertips end 6 mm beyond the TCP; the
finger pads span 36 mm along z (from 30 mm behind the TCP to 6 mm beyond it). The body is
welded to a mocap body that follows the commanded pose; the fingers are position-
controlled with a 30 N force limit per finger.

State and action (10,) float32 = [TCP position (3), 6D rotation (6), gripper width (1)],
all in the base frame; the action is the target state of the next control step (10 Hz).
The env interpolates the mocap pose and finger targets inside the 50 physics substeps
(2 ms) and limits speed to 0.6 m/s, 6 rad/s and 0.15 m/s for the fingers.
"""

from __future__ import annotations

import numpy as np

import mujoco

from kdil_studio.data.episode import CONTROL_HZ
from kdil_studio.errors import InputError
from kdil_studio.geometry.transforms import quat_slerp, rotation_from_6d, rotation_to_6d
from kdil_studio.sim.cameras import Renderer, camera_mjcf, default_cameras
from kdil_studio.sim.objects.base import ObjectInstance, fmt, quat_about_z, quat_from_matrix
from kdil_studio.sim.objects.registry import get_instance, list_instances
from kdil_studio.sim.tasks import Task, make_task

TIMESTEP = 0.002
N_SUBSTEPS = int(round(1.0 / CONTROL_HZ / TIMESTEP))  # 50
N_INTERP = 10  # mocap/finger target updates per control step
MAX_WIDTH = 0.085
MAX_LIN_STEP = 0.06  # m per control step (0.6 m/s)
MAX_ROT_STEP = 0.6  # rad per control step
MAX_WIDTH_STEP = 0.015  # m per control step (0.15 m/s, Robotiq-like)
FINGER_FORCE = 30.0  # N per finger
HOME_POS = np.array([0.35, 0.0, 0.30])
HOME_ROT = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # pointing down
WORKSPACE_LO = np.array([-0.2, -0.7, -0.005])
WORKSPACE_HI = np.array([1.1, 0.7, 0.8])

HEADLIGHT_XML = '<headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>'
"""The world's ambient light (inside ``<visual>``)."""
TABLE_ASSETS_XML = """
    <texture name="tabletex" type="2d" builtin="checker" rgb1="0.62 0.60 0.56" rgb2="0.58 0.56 0.52"
             width="256" height="256"/>
    <material name="tablemat" texture="tabletex" texrepeat="8 8"/>"""
"""The table's texture and material (inside ``<asset>``)."""
STAGE_XML = """
    <light name="top" pos="0.5 0 1.5" dir="0 0 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="0.3 0.3 0.32 1"/>
    <geom name="table" type="box" pos="0.45 0 -0.02" size="0.6 0.7 0.02" material="tablemat"/>"""
"""Key light, floor and table (inside ``<worldbody>``); the scan world of
:mod:`kdil_studio.bench.scans` stands its objects on the same stage under the same light."""

PAD = 'friction="1.6 0.01 0.0002" condim="4" solref="0.004 1" solimp="0.95 0.99 0.001"'


def _gripper_xml() -> str:
    home = f'pos="{fmt(HOME_POS)}" quat="{fmt(quat_from_matrix(HOME_ROT))}"'
    def finger(side: str, sign: int) -> str:
        y = 0.004 * sign
        return (
            f'<body name="finger_{side}" gravcomp="1">'
            f'<joint name="finger_{side}" type="slide" axis="0 {sign} 0" range="0 {MAX_WIDTH / 2}" '
            f'damping="20" armature="0.1"/>'
            f'<geom name="pad_{side}" type="box" pos="0 {y} -0.012" size="0.011 0.004 0.018" '
            f'rgba="0.15 0.15 0.15 1" mass="0.03" {PAD}/>'
            f'<geom name="link_{side}" type="box" pos="0 {y * 1.25} -0.045" size="0.009 0.005 0.015" '
            f'rgba="0.55 0.55 0.58 1" mass="0.03"/>'
            "</body>"
        )

    return (
        f'<body name="gripper" gravcomp="1" {home}>'
        '<freejoint name="gripper/free"/>'
        '<site name="tcp" pos="0 0 0" size="0.004" rgba="1 0 0 0"/>'
        '<geom name="palm" type="box" pos="0 0 -0.075" size="0.018 0.055 0.015" rgba="0.25 0.25 0.28 1" mass="0.4"/>'
        '<geom name="wrist" type="cylinder" pos="0 0 -0.115" size="0.032 0.025" rgba="0.35 0.35 0.38 1" '
        'mass="0.3" contype="0" conaffinity="0"/>'
        + finger("l", 1)
        + finger("r", -1)
        + "</body>"
    )


def build_mjcf(task: Task, objects: list[ObjectInstance], cameras_xml: str = "") -> str:
    """The full MJCF of a task world (objects at the origin; reset places them)."""
    obj_xml = "".join(obj.mjcf(role) for role, obj in zip(task.roles, objects))
    return f"""
<mujoco model="kdil_{task.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10"
          gravity="0 0 -9.81"/>
  <size memory="20M"/>
  <visual><global offwidth="640" offheight="480"/>
    {HEADLIGHT_XML}</visual>
  <default><geom friction="0.9 0.005 0.0001" solref="0.004 1"/></default>
  <asset>{TABLE_ASSETS_XML}
  </asset>
  <worldbody>{STAGE_XML}
    {cameras_xml}
    <body name="gripper_mocap" mocap="true" pos="{fmt(HOME_POS)}" quat="{fmt(quat_from_matrix(HOME_ROT))}"/>
    {_gripper_xml()}
    {obj_xml}
  </worldbody>
  <equality>
    <weld name="gripper_weld" body1="gripper_mocap" body2="gripper" relpose="0 0 0 1 0 0 0" solref="0.01 1"
          solimp="0.95 0.99 0.001"/>
  </equality>
  <actuator>
    <position name="finger_l" joint="finger_l" kp="5000" ctrlrange="0 {MAX_WIDTH / 2}"
              forcerange="-{FINGER_FORCE} {FINGER_FORCE}"/>
    <position name="finger_r" joint="finger_r" kp="5000" ctrlrange="0 {MAX_WIDTH / 2}"
              forcerange="-{FINGER_FORCE} {FINGER_FORCE}"/>
  </actuator>
</mujoco>
"""


def _quat_angle(q0: np.ndarray, q1: np.ndarray) -> float:
    return float(2 * np.arccos(np.clip(abs(np.dot(q0, q1)), 0, 1)))


def body_pose_matrix(data: mujoco.MjData, body_id: int) -> np.ndarray:
    """(4, 4) float64 pose of body ``body_id`` in the world (= robot base) frame."""
    pose = np.eye(4)
    pose[:3, :3] = data.xmat[body_id].reshape(3, 3)
    pose[:3, 3] = data.xpos[body_id]
    return pose


class SimEnv:
    """A task world: ``reset(seed)``, ``step(action)``, ground-truth readouts, success.

    Args:
        task: "mug", "tool" or "drawer".
        instance: object instance name or :class:`ObjectInstance` (default: the seen one).
        seed: seed of the first reset.
        render: build a :class:`kdil_studio.sim.cameras.Renderer` for ``render_views``.
        depth_noise: whether ``render_views`` callers should add depth noise (stored flag).
    """

    def __init__(self, task: str, instance: str | ObjectInstance | None = None, seed: int = 0,
                 render: bool = False, depth_noise: bool = True) -> None:
        self.task: Task = make_task(task)
        if instance is None:
            instance = list_instances(task)["seen"][0]
        self.instance = get_instance(instance) if isinstance(instance, str) else instance
        self.objects: list[ObjectInstance] = self.task.objects(self.instance)
        self.roles: list[str] = list(self.task.roles)
        self.cameras = default_cameras()
        self.xml = build_mjcf(self.task, self.objects, "".join(camera_mjcf(c) for c in self.cameras))
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        self.depth_noise = depth_noise
        self._renderer = None
        self._render = render
        m = self.model
        self._bid = {r: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, r) for r in self.roles}
        self._gripper_bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "gripper")
        self._mocap_id = int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "gripper_mocap")])
        self._fj = [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"finger_{s}")] for s in "lr"]
        self._gripper_qadr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "gripper/free")]
        self._gripper_dadr = m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "gripper/free")]
        # geom -> task object index (segmentation) and geom groups for contact queries
        root = m.body_rootid[m.geom_bodyid]
        self.geom_object = np.full(m.ngeom, -1, dtype=np.int16)
        for i, r in enumerate(self.roles):
            self.geom_object[root == self._bid[r]] = i
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom)]
        self._geom_names = names
        self._groups: dict[str, set[int]] = {r: set(np.flatnonzero(self.geom_object == i).tolist())
                                             for i, r in enumerate(self.roles)}
        self._groups["table"] = {names.index("table")}
        self._groups["gripper"] = set(np.flatnonzero(root == self._gripper_bid).tolist())
        for s in "lr":
            self._groups[f"finger_{s}"] = {names.index(f"pad_{s}"), names.index(f"link_{s}")}
        self._masks: dict[str, np.ndarray] = {}
        self._kp_names: list[str] = []
        self._kp_local: list[np.ndarray] = []
        self._kp_body: list[int] = []
        for role, obj in zip(self.roles, self.objects):
            for k, v in obj.keypoints.items():
                suffix = obj.keypoint_bodies.get(k, "")
                body = role if not suffix else f"{role}/{suffix}"
                self._kp_names.append(f"{role}/{k}")
                self._kp_local.append(np.asarray(v, dtype=np.float64))
                self._kp_body.append(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body))
        self._kp_local_arr = np.stack(self._kp_local)
        self._kp_body_arr = np.array(self._kp_body)
        self._slide_qadr = None
        if task == "drawer":
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "drawer/slide")
            self._slide_qadr = m.jnt_qposadr[jid]
        self.seed = seed
        self.t = 0
        self.reset(seed)

    # ------------------------------------------------------------------ reset / step
    def reset(self, seed: int | None = None) -> None:
        """Randomise the layout from ``seed``, put the gripper home (open), settle 0.2 s."""
        if seed is not None:
            self.seed = int(seed)
        rng = np.random.default_rng(self.seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        layout = self.task.sample_layout(rng, self.objects)
        for role, obj in zip(self.roles, self.objects):
            pos, yaw = layout.placements[role]
            q = quat_about_z(yaw)
            bid = self._bid[role]
            if obj.free:
                jid = m.body_jntadr[bid]
                adr = m.jnt_qposadr[jid]
                d.qpos[adr:adr + 3] = pos
                d.qpos[adr + 3:adr + 7] = q
            else:
                m.body_pos[bid] = pos
                m.body_quat[bid] = q
        hq = quat_from_matrix(HOME_ROT)
        d.mocap_pos[self._mocap_id] = HOME_POS
        d.mocap_quat[self._mocap_id] = hq
        a = self._gripper_qadr
        d.qpos[a:a + 3] = HOME_POS
        d.qpos[a + 3:a + 7] = hq
        for adr in self._fj:
            d.qpos[adr] = MAX_WIDTH / 2
        d.ctrl[:] = MAX_WIDTH / 2
        self._width_cmd = MAX_WIDTH
        mujoco.mj_forward(m, d)
        mujoco.mj_step(m, d, nstep=100)
        self.task.reset_log()
        self.t = 0

    def step(self, action: np.ndarray) -> None:
        """Advance one control step (0.1 s) toward the target state ``action`` (10,)."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (10,) or not np.all(np.isfinite(action)):
            raise InputError(f"action must be a finite (10,) array, got shape {action.shape}")
        m, d = self.model, self.data
        p0 = d.mocap_pos[self._mocap_id].copy()
        q0 = d.mocap_quat[self._mocap_id].copy()
        p1 = np.clip(action[:3], WORKSPACE_LO, WORKSPACE_HI)
        dp = p1 - p0
        n = np.linalg.norm(dp)
        if n > MAX_LIN_STEP:
            p1 = p0 + dp * (MAX_LIN_STEP / n)
        q1 = quat_from_matrix(rotation_from_6d(action[3:9]))
        if np.dot(q0, q1) < 0:
            q1 = -q1
        ang = _quat_angle(q0, q1)
        if ang > MAX_ROT_STEP:
            q1 = quat_slerp(q0, q1, MAX_ROT_STEP / ang)
        w0 = self._width_cmd
        w1 = float(np.clip(action[9], 0.0, MAX_WIDTH))
        w1 = w0 + float(np.clip(w1 - w0, -MAX_WIDTH_STEP, MAX_WIDTH_STEP))
        per = N_SUBSTEPS // N_INTERP
        for k in range(1, N_INTERP + 1):
            t = k / N_INTERP
            d.mocap_pos[self._mocap_id] = p0 + t * (p1 - p0)
            d.mocap_quat[self._mocap_id] = quat_slerp(q0, q1, t)
            d.ctrl[:] = (w0 + t * (w1 - w0)) / 2
            mujoco.mj_step(m, d, nstep=per)
        self._width_cmd = w1
        self.t += 1
        self.task.update(self)

    def move_object(self, role: str, shift_xy: np.ndarray, turn: float, settle: int = 50) -> None:
        """Teleport the free object ``role`` by ``shift_xy`` (2,) metres in the base frame and
        ``turn`` radians about the vertical through its origin (a scripted push), at rest;
        then ``settle`` physics substeps. The control step count is unchanged.

        Raises:
            InputError: ``role`` is not a free object of this task (the drawer's cabinet is fixed).
        """
        if role not in self._bid or not self.objects[self.roles.index(role)].free:
            raise InputError(f"{role!r} is not a free object of the {self.task.name} task")
        m, d = self.model, self.data
        jid = m.body_jntadr[self._bid[role]]
        adr, dof = m.jnt_qposadr[jid], m.jnt_dofadr[jid]
        d.qpos[adr:adr + 2] += np.asarray(shift_xy, dtype=np.float64)
        q = np.empty(4)
        mujoco.mju_mulQuat(q, quat_about_z(turn), d.qpos[adr + 3:adr + 7].copy())
        d.qpos[adr + 3:adr + 7] = q
        d.qvel[dof:dof + 6] = 0.0
        mujoco.mj_forward(m, d)
        mujoco.mj_step(m, d, nstep=settle)

    # ------------------------------------------------------------------ readouts
    def tcp_pose(self) -> np.ndarray:
        """(4, 4) float64 pose of the gripper TCP in the base frame."""
        return body_pose_matrix(self.data, self._gripper_bid)

    def gripper_width(self) -> float:
        """Current opening between the finger pads, metres."""
        return float(self.data.qpos[self._fj[0]] + self.data.qpos[self._fj[1]])

    def state(self) -> np.ndarray:
        """(10,) float32 robot state: TCP position, 6D rotation, gripper width."""
        T = self.tcp_pose()
        return np.concatenate([T[:3, 3], rotation_to_6d(T[:3, :3]), [self.gripper_width()]]).astype(np.float32)

    def body_pose(self, role: str) -> np.ndarray:
        """(4, 4) float64 pose of a task object's root body (drawer: the cabinet)."""
        return body_pose_matrix(self.data, self._bid[role])

    def object_poses(self) -> np.ndarray:
        """(n_objects, 4, 4) float32 poses of the task objects in ``roles`` order."""
        return np.stack([self.body_pose(r) for r in self.roles]).astype(np.float32)

    @property
    def keypoint_names(self) -> list[str]:
        """Names ``<role>/<keypoint>`` of the rows of :meth:`keypoints_gt`."""
        return list(self._kp_names)

    def keypoints_gt(self) -> tuple[np.ndarray, list[str]]:
        """(K, 3) float32 ground-truth keypoints in the base frame, and their names."""
        R = self.data.xmat[self._kp_body_arr].reshape(-1, 3, 3)
        p = self.data.xpos[self._kp_body_arr]
        world = np.einsum("kij,kj->ki", R, self._kp_local_arr) + p
        return world.astype(np.float32), list(self._kp_names)

    def keypoints_dict(self) -> dict[str, np.ndarray]:
        kp, names = self.keypoints_gt()
        return {n: kp[i].astype(np.float64) for i, n in enumerate(names)}

    def drawer_opening(self) -> float:
        """Drawer slide position in metres (0 = closed); 0 for other tasks."""
        return 0.0 if self._slide_qadr is None else float(self.data.qpos[self._slide_qadr])

    def part_geoms(self, role: str, part: str) -> set[int]:
        """Geom ids of ``role`` whose name starts with ``<role>/<part>``."""
        pre = f"{role}/{part}"
        return {g for g in self._groups[role] if self._geom_names[g].startswith(pre)}

    def _contact_pairs(self) -> np.ndarray:
        n = self.data.ncon
        if n == 0:
            return np.zeros((0, 2), dtype=int)
        return np.array(self.data.contact.geom[:n]).reshape(n, 2)

    def _mask(self, group: str) -> np.ndarray:
        m = self._masks.get(group)
        if m is None:
            m = np.zeros(self.model.ngeom, dtype=bool)
            m[list(self._groups[group])] = True
            self._masks[group] = m
        return m

    def touching(self, a: str, b: str) -> bool:
        """Whether any geom of group ``a`` touches any of group ``b`` (roles, "table", "gripper")."""
        pairs = self._contact_pairs()
        if len(pairs) == 0:
            return False
        ma, mb = self._mask(a), self._mask(b)
        g1, g2 = pairs[:, 0], pairs[:, 1]
        return bool(np.any((ma[g1] & mb[g2]) | (mb[g1] & ma[g2])))

    def finger_contacts(self, role: str) -> tuple[set[int], set[int]]:
        """Geoms of ``role`` touched by the left and by the right finger."""
        pairs = self._contact_pairs()
        out = []
        if len(pairs) == 0:
            return set(), set()
        mo = self._mask(role)
        g1, g2 = pairs[:, 0], pairs[:, 1]
        for s in "lr":
            mf = self._mask(f"finger_{s}")
            hit = np.concatenate([g2[mf[g1] & mo[g2]], g1[mf[g2] & mo[g1]]])
            out.append(set(hit.tolist()))
        return out[0], out[1]

    def success(self) -> bool:
        """Task success read from the physics state (see kdil_studio.sim.tasks)."""
        return bool(self.task.success(self))

    def failure(self) -> str | None:
        """A message when the episode reached an irreversible failure, else None."""
        return self.task.failure(self)

    # ------------------------------------------------------------------ rendering
    def render_views(self) -> dict:
        """Camera name -> RenderedView (rgb, depth_m, geom_id) of every default camera."""
        if self._renderer is None:
            self._renderer = Renderer(self.model, self.cameras)
        return self._renderer.render(self.data)

    def segmentation(self, geom_id: np.ndarray) -> np.ndarray:
        """(H, W) int16 object index image from a geom-id image (-1 = background)."""
        geom_id = np.asarray(geom_id)
        seg = np.full(geom_id.shape, -1, dtype=np.int16)
        valid = geom_id >= 0
        seg[valid] = self.geom_object[geom_id[valid]]
        return seg

    def close(self) -> None:
        if self._renderer is not None and hasattr(self._renderer, "close"):
            self._renderer.close()
        self._renderer = None
