"""Scripted experts from ground-truth state, and expert episodes.

Each expert is a generator of actions (10,) that reads the ground-truth physics state
between steps (object poses, instance parameters), moving through waypoints with
minimum-jerk interpolation at 10 Hz, so demonstrations are smooth.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from kdil_studio.geometry.transforms import quat_slerp, quat_to_matrix, rotation_from_6d, rotation_to_6d
from kdil_studio.sim.objects.base import quat_from_matrix
from kdil_studio.sim.world import MAX_WIDTH, SimEnv

PAD_CENTRE_BEHIND_TCP = 0.012  # finger pad centre lies 12 mm behind the TCP along -z


def _min_jerk(t: np.ndarray) -> np.ndarray:
    return 10 * t**3 - 15 * t**4 + 6 * t**5


def _axis_angle(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, float)
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _frame(z_axis, y_axis) -> np.ndarray:
    """Rotation with the given z axis and (orthogonalised) y axis."""
    z = np.asarray(z_axis, float) / np.linalg.norm(z_axis)
    y = np.asarray(y_axis, float) - np.dot(y_axis, z) * z
    y /= np.linalg.norm(y)
    return np.stack([np.cross(y, z), y, z], axis=1)


def _grasp_yaw_frame(direction: np.ndarray) -> np.ndarray:
    """Top-down grasp frame (z down) whose x axis is the horizontal unit ``direction``.

    The gripper is symmetric under a half turn, so the frame with x = -direction grasps
    the same; the experts nevertheless always take x = +direction rather than the nearer
    of the two. The target orientation is then a continuous function of the object's yaw
    (the nearer-of-two choice jumps by 180 degrees where the object's yaw is 90 degrees
    from the gripper's), which a policy can read from the keypoints. Trained on
    demonstrations with the jump, mug policies came down 26-89 degrees off the handle
    (oracle keypoints, 6/20) and succeeded 4/20 (fine keypoints, 12000 steps); on
    demonstrations with this frame and the same training, 18/20.
    """
    return _frame([0, 0, -1], np.cross([0, 0, -1], direction))


def _closest_of(rot_candidates: list[np.ndarray], ref: np.ndarray) -> np.ndarray:
    return max(rot_candidates, key=lambda R: np.trace(ref.T @ R))


class _Cmd:
    """The commanded (target) state the expert is moving; emits smooth segments."""

    def __init__(self, env: SimEnv):
        s = env.state()
        self.pos = s[:3].astype(float)
        self.rot = rotation_from_6d(s[3:9].astype(float))
        self.width = float(s[9])

    def action(self) -> np.ndarray:
        return np.concatenate([self.pos, rotation_to_6d(self.rot), [self.width]]).astype(np.float32)

    def move(self, pos=None, rot=None, width=None, n: int = 10) -> Iterator[np.ndarray]:
        p0, r0, w0 = self.pos.copy(), self.rot.copy(), self.width
        p1 = p0 if pos is None else np.asarray(pos, float)
        r1 = r0 if rot is None else np.asarray(rot, float)
        w1 = w0 if width is None else float(width)
        q0, q1 = quat_from_matrix(r0), quat_from_matrix(r1)
        for t in _min_jerk(np.arange(1, n + 1) / n):
            self.pos = p0 + t * (p1 - p0)
            self.rot = quat_to_matrix(quat_slerp(q0, q1, t))
            self.width = w0 + t * (w1 - w0)
            yield self.action()

    def hold(self, n: int) -> Iterator[np.ndarray]:
        for _ in range(n):
            yield self.action()


def mug_expert(env: SimEnv) -> Iterator[np.ndarray]:
    """Pinch the handle from above, lift, stand the mug on the coaster, release, retreat."""
    cmd = _Cmd(env)
    kp = env.keypoints_dict()
    mug = env.body_pose("mug")
    d = mug[:3, 0].copy()
    d[2] = 0
    d /= np.linalg.norm(d)
    # z down; fingers close along the handle's normal (mug y); x_g = d (see _grasp_yaw_frame)
    rot = _grasp_yaw_frame(d)
    grasp = kp["mug/handle_outer"].copy()
    grasp[2] -= PAD_CENTRE_BEHIND_TCP  # pad centre at the handle's outer strut
    grasp[2] = max(grasp[2], 0.012)
    above = grasp + [0, 0, 0.12]
    yield from cmd.move(above, rot, MAX_WIDTH, n=22)
    yield from cmd.move(grasp, n=14)
    yield from cmd.move(width=0.0, n=7)
    yield from cmd.hold(3)
    lift = grasp + [0, 0, 0.15]
    yield from cmd.move(lift, n=14)
    yield from cmd.hold(2)
    # re-plan from the mug's actual pose in the hand
    kp = env.keypoints_dict()
    mug = env.body_pose("mug")
    base = kp["mug/base_centre"]
    tilt_drop = env.instance.params["radius"] * np.sqrt(max(0.0, 1 - mug[2, 2] ** 2))
    target_base = kp["coaster/centre"] + [0, 0, 0.004 + tilt_drop]
    place = cmd.pos + (target_base - base)  # shift the command: keeps the tracking offset
    yield from cmd.move(place + [0, 0, 0.06], n=20)
    yield from cmd.move(place, n=12)
    yield from cmd.hold(2)
    yield from cmd.move(width=MAX_WIDTH, n=7)
    yield from cmd.hold(2)
    yield from cmd.move(cmd.pos + [0, 0, 0.12], n=12)
    yield from cmd.hold(4)


def tool_expert(env: SimEnv) -> Iterator[np.ndarray]:
    """Pinch the tool's handle near its centre, turn it handle-down, drop it in the holder."""
    cmd = _Cmd(env)
    kp = env.keypoints_dict()
    tool = env.body_pose("tool")
    u = tool[:3, 0].copy()
    u[2] = 0
    u /= np.linalg.norm(u)
    rot = _grasp_yaw_frame(u)
    centre = tool[:3, 3] + tool[:3, :3] @ np.array([-0.006, 0.0, 0.0])
    grasp = np.array([centre[0], centre[1], 0.009])
    yield from cmd.move(grasp + [0, 0, 0.12], rot, MAX_WIDTH, n=22)
    yield from cmd.move(grasp, n=14)
    yield from cmd.move(width=0.0, n=7)
    yield from cmd.hold(3)
    yield from cmd.move(grasp + [0, 0, 0.10], n=10)
    # turn the handle down: rotate about the finger axis so that u -> +z
    kp = env.keypoints_dict()
    axis_now = kp["tool/head_tip"] - kp["tool/handle_end"]
    axis_now /= np.linalg.norm(axis_now)
    rot_axis = np.cross(axis_now, [0, 0, 1])
    ang = np.arccos(np.clip(axis_now[2], -1, 1))
    R_up = _axis_angle(rot_axis, ang) @ cmd.rot
    yield from cmd.move(cmd.pos + [0, 0, 0.14], R_up, n=18)
    yield from cmd.hold(3)
    kp = env.keypoints_dict()
    tcp = env.tcp_pose()[:3, 3]
    end_off = kp["tool/handle_end"] - tcp  # handle end relative to the TCP (below it)
    holder = kp["holder/rim_centre"]
    rim = holder[2]
    # lowest handle-end height: 1.5 cm above the holder floor, with the fingers 1.8 cm
    # above the rim
    final_z = max(kp["holder/base_centre"][2] + 0.015, rim + 0.018 + end_off[2])
    track = cmd.pos - tcp  # keep the weld's tracking offset
    yield from cmd.move(np.array([holder[0], holder[1], rim + 0.03]) - end_off + track, n=20)
    yield from cmd.hold(2)
    final_end = np.array([holder[0], holder[1], final_z])
    yield from cmd.move(final_end - end_off + track, n=14)
    yield from cmd.hold(2)
    yield from cmd.move(width=MAX_WIDTH, n=6)
    yield from cmd.hold(3)
    back = -cmd.rot[:, 2]
    back[2] = 0
    back = back / max(np.linalg.norm(back), 1e-9)
    yield from cmd.move(cmd.pos + 0.08 * back + [0, 0, 0.05], n=12)
    yield from cmd.hold(4)


def drawer_expert(env: SimEnv) -> Iterator[np.ndarray]:
    """Approach the handle horizontally, pinch it vertically, pull 11 cm and hold it.

    The demonstration ends holding the handle: it does not release and back off. Released
    11 cm out, the open gripper stood 1 cm from its pre-grasp pose, 50 steps later. The
    keypoints are the first frame's, so only the progress feature told the two apart.
    Policies trained on those demonstrations stopped at the pre-grasp pose in 6 of 20
    seen rollouts and backed off without grasping, as after a release. This happened with
    oracle keypoints too. Trained the same way on demonstrations that end holding, fine
    and top-1 policies succeeded 20/20 seen and 10/10 unseen. The task succeeds at 3 cm,
    during the pull.
    """
    cmd = _Cmd(env)
    cab = env.body_pose("drawer")
    p = env.instance.params
    n = cab[:3, 0].copy()
    n[2] = 0
    n /= np.linalg.norm(n)
    handle_axis = cab[:3, :3] @ np.array([p["handle_standoff"], 0, p["handle_z"]]) + cab[:3, 3]
    cands = [_frame(-n, [0, 0, s]) for s in (1, -1)]
    rot = _closest_of(cands, cmd.rot)
    grasp = handle_axis - PAD_CENTRE_BEHIND_TCP * n
    pre = grasp + 0.10 * n
    yield from cmd.move(pre + [0, 0, 0.04], rot, MAX_WIDTH, n=20)
    yield from cmd.move(pre, n=8)
    yield from cmd.move(grasp, n=12)
    yield from cmd.move(width=0.0, n=7)
    yield from cmd.hold(3)
    yield from cmd.move(grasp + 0.11 * n, n=20)
    yield from cmd.hold(4)


EXPERTS = {"mug": mug_expert, "tool": tool_expert, "drawer": drawer_expert}


def run_expert(env: SimEnv, record=None) -> bool:
    """Roll the task's expert out in ``env`` (already reset); returns success.

    ``record(env, action)`` is called before each step with the action about to run.
    """
    for action in EXPERTS[env.task.name](env):
        if record is not None:
            record(env, action)
        env.step(action)
        if env.failure() is not None:
            break
    return env.success()


def run_expert_episode(task: str, instance: str | None = None, seed: int = 0, render: bool = True,
                       depth_noise: bool = True):
    """One expert demonstration as an :class:`kdil_studio.data.episode.Episode`.

    Frames per step t: ``state`` (before the step), ``action`` (its target), ``object_pose``,
    ``keypoints_gt`` and, when ``render``, ``<cam>/rgb``, ``<cam>/depth`` (uint16 mm, with
    noise when ``depth_noise``, else exact rounding, via ``cameras.add_depth_noise``) and
    ``<cam>/segmentation`` (int16 object index).
    """
    from kdil_studio.data.episode import Episode

    env = SimEnv(task, instance, seed=seed, render=render, depth_noise=depth_noise)
    rng = np.random.default_rng(seed + 7919)
    rec: dict[str, list] = {"state": [], "action": [], "object_pose": [], "keypoints_gt": []}
    add_noise = None
    if render:
        from kdil_studio.sim.cameras import add_depth_noise as add_noise

    def record(e: SimEnv, action: np.ndarray) -> None:
        rec["state"].append(e.state())
        rec["action"].append(np.asarray(action, np.float32))
        rec["object_pose"].append(e.object_poses())
        rec["keypoints_gt"].append(e.keypoints_gt()[0])
        if render:
            for name, view in e.render_views().items():
                depth = add_noise(view.depth_m, rng, enabled=depth_noise)
                rec.setdefault(f"{name}/rgb", []).append(view.rgb)
                rec.setdefault(f"{name}/depth", []).append(depth)
                rec.setdefault(f"{name}/segmentation", []).append(e.segmentation(view.geom_id))

    success = run_expert(env, record)
    frames = {k: np.stack(v) for k, v in rec.items()}
    ep = Episode(
        task=task, instance=env.instance.name, seed=int(seed), cameras=list(env.cameras),
        objects=list(env.roles), keypoint_names=env.keypoint_names, frames=frames,
        success=bool(success), params=dict(env.instance.params),
    )
    env.close()
    return ep


def expert_success_rate(task: str, split: str = "seen", n_seeds: int = 10, start_seed: int = 0) -> dict:
    """Expert success over ``n_seeds`` seeds for every instance of ``split`` (physics only).

    Returns ``{"task", "split", "n", "successes", "rate", "per_instance": {name: [k, n]},
    "failures": [(instance, seed, reason)]}``.
    """
    from kdil_studio.sim.objects.registry import list_instances

    names = list_instances(task)[split]
    per: dict[str, list[int]] = {}
    fails = []
    for name in names:
        env = SimEnv(task, name, seed=start_seed)
        k = 0
        for s in range(start_seed, start_seed + n_seeds):
            env.reset(s)
            ok = run_expert(env)
            k += int(ok)
            if not ok:
                fails.append((name, s, env.failure() or "not successful"))
        per[name] = [k, n_seeds]
    n = sum(v[1] for v in per.values())
    succ = sum(v[0] for v in per.values())
    return {"task": task, "split": split, "n": n, "successes": succ, "rate": succ / max(n, 1),
            "per_instance": per, "failures": fails}
