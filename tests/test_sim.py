"""The MuJoCo stand-in world: objects, physics-read success, scripted experts."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from kdil_studio.errors import InputError, NotFoundError
from kdil_studio.geometry.transforms import rotation_from_6d, rotation_to_6d
from kdil_studio.sim.experts import EXPERTS, expert_success_rate, run_expert, run_expert_episode
from kdil_studio.sim.objects import get_instance, list_instances, random_instance
from kdil_studio.sim.objects.base import quat_from_matrix
from kdil_studio.sim.world import SimEnv

# ---------------------------------------------------------------- objects


def test_splits_have_enough_distinct_instances():
    mins = {"mug": 5, "tool": 4, "drawer": 2}
    for task, n_unseen in mins.items():
        split = list_instances(task)
        assert len(split["seen"]) == 1
        assert len(split["unseen"]) >= n_unseen
        assert split["seen"][0] not in split["unseen"]
        insts = [get_instance(n) for n in split["seen"] + split["unseen"]]
        colors = np.array([i.rgba[:3] for i in insts])
        # every pair differs clearly in color (> 0.15 in RGB) or in shape
        for a, b in itertools.combinations(range(len(insts)), 2):
            assert np.abs(colors[a] - colors[b]).max() > 0.15 or insts[a].params != insts[b].params


def test_unknown_instance_and_task_are_user_errors():
    with pytest.raises(NotFoundError):
        get_instance("mug_nonexistent")
    with pytest.raises(NotFoundError):
        list_instances("juggling")


@pytest.mark.parametrize(
    "task,same",
    [
        ("mug", ["handle_top", "handle_outer", "handle_bottom", "base_centre"]),
        ("tool", ["handle_end", "head_tip", "neck"]),
        ("drawer", ["handle_centre", "front_top_left", "front_bottom_right"]),
    ],
)
def test_keypoint_part_coordinates_agree_across_instances(task, same):
    split = list_instances(task)
    insts = [get_instance(n) for n in split["seen"] + split["unseen"]]
    ref = insts[0]
    ref_c = ref.part_coordinates(np.stack([ref.keypoints[k] for k in same]))
    assert ref_c.dtype == np.float32 and ref_c.shape == (len(same), ref.n_part_channels)
    for inst in insts[1:]:
        c = inst.part_coordinates(np.stack([inst.keypoints[k] for k in same]))
        np.testing.assert_allclose(c, ref_c, atol=0.02, err_msg=inst.name)


def test_mug_handle_points_map_to_the_handle_part_and_body_points_to_the_body():
    for name in sum(list_instances("mug").values(), []):
        mug = get_instance(name)
        c = mug.part_coordinates(np.stack([mug.keypoints[k] for k in ("handle_top", "handle_outer", "rim_left", "base_centre")]))
        assert c[:2, 1].tolist() == [1.0, 1.0], name  # handle one-hot
        assert c[2:, 0].tolist() == [1.0, 1.0], name  # body one-hot
        # the outer handle surface point (centre line + thickness outward) keeps s = 0.5
        outer = mug.keypoints["handle_outer"] + np.array([mug.params["handle_thickness"], 0, 0], np.float32)
        oc = mug.part_coordinates(outer[None])[0]
        assert oc[1] == 1.0 and abs(oc[2]) < 0.05 and abs(abs(oc[3]) - 1.0) < 0.05


def test_part_coordinates_reject_bad_shape():
    with pytest.raises(InputError):
        get_instance("mug_classic").part_coordinates(np.zeros((4, 2)))


def test_random_instances_are_reproducible_and_build():
    for cat in ("mug", "tool", "drawer"):
        a = random_instance(cat, np.random.default_rng(5))
        b = random_instance(cat, np.random.default_rng(5))
        assert a.params == b.params and a.name == b.name
        env = SimEnv(cat, a, seed=1)
        assert env.object_poses().shape == (len(env.roles), 4, 4)


def test_mug_handle_opening_is_open_for_collisions():
    """A ray through the middle of the handle's opening (along the mug's y) hits nothing,
    while a parallel ray through the handle's outer strut hits the handle."""
    import mujoco

    for name in sum(list_instances("mug").values(), []):
        env = SimEnv("mug", name, seed=0)
        p = env.instance.params
        pose = env.body_pose("mug")
        y_axis = pose[:3, 1].copy()

        def ray(x_local):
            start = pose[:3, :3] @ np.array([x_local, -0.05, p["handle_z"]]) + pose[:3, 3]
            gid = np.full(1, -1, dtype=np.int32)
            dist = mujoco.mj_ray(env.model, env.data, start, y_axis, None, 1, -1, gid)
            return dist, int(gid[0])

        dist, gid = ray(p["radius"] + (p["handle_reach"] - p["handle_thickness"]) / 2 + 0.001)
        assert gid < 0 or env.geom_object[gid] != 1, name
        outer = env.instance.keypoints["handle_outer"][0]
        dist, gid = ray(float(outer))
        assert gid >= 0 and env.model.geom(gid).name.startswith("mug/handle"), name


# ---------------------------------------------------------------- world


def test_state_action_layout_and_tracking():
    env = SimEnv("mug", seed=0)
    s = env.state()
    assert s.shape == (10,) and s.dtype == np.float32
    R = rotation_from_6d(s[3:9])
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-3)  # home: pointing down
    target = s.copy()
    target[:3] += [0.05, 0.03, -0.04]
    target[9] = 0.04
    for _ in range(6):
        env.step(target)
    s2 = env.state()
    assert np.linalg.norm(s2[:3] - target[:3]) < 0.003  # metres
    assert abs(s2[9] - 0.04) < 0.002
    with pytest.raises(InputError):
        env.step(np.zeros(9))


def test_geom_object_maps_task_objects():
    env = SimEnv("mug", seed=0)
    assert env.geom_object.dtype == np.int16 and env.geom_object.shape == (env.model.ngeom,)
    names = [env.model.geom(g).name for g in range(env.model.ngeom)]
    for g, n in enumerate(names):
        want = 0 if n.startswith("coaster/") else 1 if n.startswith("mug/") else -1
        assert env.geom_object[g] == want, n
    kp, kp_names = env.keypoints_gt()
    assert kp.shape == (len(kp_names), 3) and "mug/handle_top" in kp_names


def test_reset_is_reproducible_and_randomised():
    env = SimEnv("mug", seed=0)
    a = env.object_poses()
    env.reset(1)
    b = env.object_poses()
    env.reset(0)
    np.testing.assert_allclose(env.object_poses(), a, atol=1e-6)
    assert np.linalg.norm(a[1, :3, 3] - b[1, :3, 3]) > 0.01
    for seed in range(10):
        env.reset(seed)
        p = env.object_poses()[:, :3, 3]
        assert np.all((p[:, 0] >= 0.35) & (p[:, 0] <= 0.70) & (np.abs(p[:, 1]) <= 0.25))
        assert abs(env.object_poses()[1, 2, 2] - 1.0) < 1e-3  # mugs start upright


# ---------------------------------------------------------------- experts


def _cases():
    out = []
    for task in ("mug", "tool", "drawer"):
        split = list_instances(task)
        out += [(task, split["seen"][0], s) for s in (0, 1)]
        out += [(task, split["unseen"][i % len(split["unseen"])], 2 + i) for i in range(2)]
    return out


@pytest.mark.parametrize("task,instance,seed", _cases())
def test_expert_succeeds(task, instance, seed):
    env = SimEnv(task, instance, seed=seed)
    assert run_expert(env), (task, instance, seed, env.failure())
    if task == "mug":
        assert env.body_pose("mug")[2, 2] > np.cos(np.radians(15))
    if task == "drawer":
        assert env.drawer_opening() > 0.03


def test_expert_success_rate_reports_counts():
    r = expert_success_rate("drawer", "unseen", n_seeds=1)
    assert r["n"] == len(list_instances("drawer")["unseen"]) and r["successes"] == r["n"]
    assert r["rate"] == 1.0


def test_expert_episode_frames_without_rendering():
    ep = run_expert_episode("drawer", None, seed=4, render=False)
    T = ep.length
    assert 60 <= T <= 150 and ep.success
    assert ep.frames["action"].shape == (T, 10) and ep.frames["object_pose"].shape == (T, 1, 4, 4)
    assert ep.frames["keypoints_gt"].shape == (T, len(ep.keypoint_names), 3)
    assert ep.objects == ["drawer"]
    # smooth: no jump above 6 cm between consecutive actions, state follows action within 2 cm
    a, s = ep.frames["action"], ep.frames["state"]
    assert np.abs(np.diff(a[:, :3], axis=0)).max() < 0.06
    assert np.linalg.norm(s[1:, :3] - a[:-1, :3], axis=1).max() < 0.02


# ---------------------------------------------------------------- success checks reject


def _set_free_pose(env, role, R, p):
    import mujoco

    adr = env.model.jnt_qposadr[env.model.body_jntadr[env._bid[role]]]
    env.data.qpos[adr:adr + 3] = p
    env.data.qpos[adr + 3:adr + 7] = quat_from_matrix(R)
    env.data.qvel[:] = 0
    mujoco.mj_forward(env.model, env.data)


def _idle(env, n):
    s = env.state()
    for _ in range(n):
        env.step(s)


def test_success_rejects_a_tipped_mug_on_the_coaster():
    env = SimEnv("mug", seed=0)
    c = env.keypoints_dict()["coaster/centre"]
    r = env.instance.params["radius"]
    # lying on its side across the coaster, axis along -x, handle up (a handle pointing
    # down would start inside the coaster, and MuJoCo 4.1 resolves that by standing it up)
    side = np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], float)
    _set_free_pose(env, "mug", side, c + [0.05, 0, r + 0.001])
    env.task.grasp_ok = True  # pretend it was grasped at the handle
    _idle(env, 10)
    assert env.touching("mug", "coaster")
    assert not env.success()
    assert env.failure() == "mug tipped over"
    # control: the same mug upright on the coaster counts
    env.reset(0)
    _set_free_pose(env, "mug", np.eye(3), c + [0, 0, 0.001])
    env.task.grasp_ok = True
    _idle(env, 5)
    assert env.success() and env.failure() is None
    # and without the handle grasp it does not
    env.task.grasp_ok = False
    assert not env.success()


def _tool_in_holder(env, handle_down: bool):
    kp = env.keypoints_dict()
    h = kp["holder/base_centre"]
    L = env.instance.params["handle_length"] + env.instance.params["head_length"]
    # tool x axis (handle -> head) pointing up (handle down) or down (upside down)
    R = np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], float) if handle_down else np.array(
        [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)
    _set_free_pose(env, "tool", R, h + [0, 0, L / 2 + 0.01])
    env.task.grasp_ok = True
    _idle(env, 15)


def test_success_rejects_a_tool_inserted_upside_down():
    env = SimEnv("tool", seed=0)
    _tool_in_holder(env, handle_down=False)
    assert not env.task.inserted_handle_down(env)
    assert not env.success()
    env.reset(0)
    _tool_in_holder(env, handle_down=True)
    assert env.success()


def test_success_rejects_an_untouched_drawer():
    env = SimEnv("drawer", seed=0)
    _idle(env, 30)
    assert env.drawer_opening() < 0.001
    assert not env.success()


def test_mug_lifted_by_its_body_is_not_a_handle_grasp():
    """Pinching the mug body (not the handle) and lifting never sets the handle-grasp flag."""
    from kdil_studio.sim.experts import _Cmd, _frame

    env = SimEnv("mug", "mug_classic", seed=0)
    cmd = _Cmd(env)
    pose = env.body_pose("mug")
    h = env.instance.params["height"]
    # pinch the wall at the side opposite the handle, fingers across the rim
    d = -pose[:3, 0]
    rot = _frame([0, 0, -1], np.cross([0, 0, -1], np.cross([0, 0, 1], d)))
    rim = pose[:3, 3] + d * (env.instance.params["radius"] - 0.003) + [0, 0, h - 0.02]
    for a in itertools.chain(cmd.move(rim + [0, 0, 0.1], rot, 0.085, 20), cmd.move(rim, n=12),
                             cmd.move(width=0.0, n=7), cmd.move(rim + [0, 0, 0.1], n=12)):
        env.step(a)
    assert env.body_pose("mug")[2, 3] > 0.02  # it was lifted by the wall
    assert not env.task.grasp_ok


@pytest.mark.parametrize("task", ["mug", "tool"])
def test_top_down_grasp_yaw_follows_the_object_continuously(task):
    """The grasp frame's x axis is the object's x axis (handle / tool direction) at every
    object yaw, including yaws more than 90 degrees from the gripper's home yaw, where the
    nearer of the two symmetric grasps would flip by a half turn."""
    yaws = []
    for seed in range(8):
        env = SimEnv(task, list_instances(task)["seen"][0], seed=seed)
        x_obj = env.body_pose(task)[:3, 0].copy()
        x_obj[2] = 0
        x_obj /= np.linalg.norm(x_obj)
        actions = itertools.islice(EXPERTS[task](env), 30)  # the approach above the grasp (22 steps) is done
        x_grip = rotation_from_6d(np.asarray(list(actions)[-1][3:9], float))[:, 0]
        assert x_grip @ x_obj > 0.999, (task, seed)
        yaws.append(np.degrees(np.arctan2(x_obj[1], x_obj[0])))
        env.close()
    assert max(abs(y) for y in yaws) > 90  # the seeds include a yaw beyond a quarter turn from home


@pytest.mark.parametrize("task", ["mug", "tool", "drawer"])
def test_expert_never_returns_to_an_earlier_gripper_pose(task):
    """Open loop, a policy sees the first frame's keypoints and the live robot state: two
    demo states with the same TCP position and gripper width far apart in time differ only
    in progress. The drawer expert used to release the handle 1 cm from its pre-grasp pose."""
    ep = run_expert_episode(task, list_instances(task)["seen"][0], seed=3, render=False)
    s = ep.frames["state"]
    dist = np.linalg.norm(s[:, None, :3] - s[None, :, :3], axis=-1)
    same_width = np.abs(s[:, None, 9] - s[None, :, 9]) < 0.01
    t = np.arange(len(s))
    far_in_time = np.abs(t[:, None] - t[None, :]) > 15
    assert dist[same_width & far_in_time].min() > 0.04, task


def test_experts_cover_every_task():
    assert set(EXPERTS) == {"mug", "tool", "drawer"}
    assert rotation_to_6d(np.eye(3)).shape == (6,)


# ---------------------------------------------------------------- rendering (needs GL)


def _renderer_or_skip(env):
    try:
        return env.render_views()
    except Exception as exc:  # no GL context on this machine
        pytest.skip(f"offscreen rendering unavailable: {exc}")


def test_rendered_segmentation_and_depth_agree_with_the_physics_state():
    env = SimEnv("mug", "mug_classic", seed=2, render=True)
    views = _renderer_or_skip(env)
    pose = env.body_pose("mug")
    h, r = env.instance.params["height"], env.instance.params["radius"]
    centre = pose[:3, :3] @ np.array([0, 0, h / 2]) + pose[:3, 3]
    for cam in env.cameras:
        view = views[cam.name]
        seg = env.segmentation(view.geom_id)
        assert seg.dtype == np.int16 and set(np.unique(seg)) <= {-1, 0, 1}
        assert (seg == 1).sum() > 200 and (seg == 0).sum() > 200  # mug and coaster visible
        uv, z = cam.project(centre[None].astype(np.float32))
        u, v = np.round(uv[0]).astype(int)
        assert seg[v, u] == 1, cam.name
        # the visible surface is in front of the axis point by at most the radius (+1 cm)
        assert z[0] - r - 0.01 < view.depth_m[v, u] < z[0], cam.name
    env.close()
