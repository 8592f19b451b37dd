"""Rerun recordings of rollouts and demonstrations, read back with rerun.chunk.RrdReader; the replay command."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import urllib.request

import numpy as np
import pytest
import torch
from rerun.chunk import RrdReader

from kdil_studio.errors import FormatError, InputError, KdilError, NotFoundError
from kdil_studio.policy.config import tiny_config
from kdil_studio.policy.train_session import train_session
from kdil_studio.sim.rollouts import rollout_run

CAMERAS = ("front", "side")
METHODS = ("top1", "coarse", "fine")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _chunks(path) -> dict[str, dict]:
    """Entity path -> {"rows": temporal rows, "static": static rows, "timelines": set} of an .rrd."""
    out: dict[str, dict] = {}
    for chunk in RrdReader(path).store().stream():
        e = out.setdefault(chunk.entity_path.lstrip("/"), {"rows": 0, "static": 0, "timelines": set()})
        if chunk.is_static:
            e["static"] += chunk.num_rows
        else:
            e["rows"] += chunk.num_rows
            e["timelines"] |= set(chunk.timeline_names)
    return out


def _steps(path, entity: str) -> list[int]:
    """Sorted ``step`` values of the rows of ``entity``."""
    steps = []
    for chunk in RrdReader(path).store().stream():
        if chunk.entity_path.lstrip("/") == entity and not chunk.is_static:
            steps += chunk.to_record_batch().column("step").to_pylist()
    return sorted(steps)


def _demo_dataset(path, length: int, success: bool = False):
    """A rendered drawer demonstration of ``length`` steps (the gripper creeping in x)."""
    from kdil_studio.data.dataset import EpisodeDataset
    from kdil_studio.data.episode import Episode
    from kdil_studio.sim.rollouts import env_frame
    from kdil_studio.sim.world import SimEnv

    env = SimEnv("drawer", seed=1, render=True)
    frames: dict[str, list] = {}
    try:
        for _ in range(length):
            frame = env_frame(env)
            action = frame["state"].copy()
            action[0] += 0.01
            frame["action"] = action
            for k, v in frame.items():
                frames.setdefault(k, []).append(v)
            env.step(action)
        ep = Episode(task="drawer", instance=env.instance.name, seed=1, cameras=env.cameras, objects=env.roles,
                     keypoint_names=env.keypoint_names, frames={k: np.stack(v) for k, v in frames.items()},
                     success=success)
    finally:
        env.close()
    ds = EpisodeDataset.create(path, ep.cameras)
    ds.append(ep)
    return ds


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A tiny drawer session with an oracle run and a recorded 2-episode rollout of it."""
    from kdil_studio.data.dataset import EpisodeDataset
    from kdil_studio.sim.experts import run_expert_episode

    from kdil_studio.sim.presets import create_preset_session, seed_templates

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("sessions")
    seed_templates(create_preset_session("tiny", "drawer", root))
    demos = [run_expert_episode("drawer", seed=s, render=False) for s in range(2)]
    ds = EpisodeDataset.create(root / "tiny" / "drawer_seen.zarr", demos[0].cameras)
    for d in demos:
        ds.append(d)
    run = train_session("tiny", obs="oracle", steps=20, seed=3, root=root, config=tiny_config(), run="r")
    partial = []

    def on_progress(stage, done, total, row):
        if done == 0:  # the call before the first episode: nothing written yet
            assert row == {} and not (run / "rollouts" / "seen_s7.json").exists()
            return
        partial.append(json.loads((run / "rollouts" / "seen_s7.json").read_text()))

    result = rollout_run(run, episodes=2, instances="seen", seed=7, time_limit=12, progress=on_progress)
    torch.set_num_threads(threads)
    return {"root": root, "dir": root / "tiny", "run": run, "result": result, "partial": partial}


def test_rollout_recording_entities_timelines_and_rows(session):
    result = session["result"]
    row = result["episodes"][0]
    assert row["rrd"] == "rollouts/r/seen_s7_ep000.rrd"
    path = session["dir"] / row["rrd"]
    steps, replans = row["steps"], row["replans"]
    n_exec = tiny_config().n_action_steps
    assert replans == math.ceil(steps / n_exec)
    ents = _chunks(path)
    # every step: the end effector, the gripper and the state / action plots
    for e in ("world/ee", "world/ee/gripper", *(f"plots/{k}/{p}" for k in ("state", "action")
                                                 for p in ("position", "rotation", "gripper"))):
        assert ents[e]["rows"] == steps, e
        assert ents[e]["timelines"] == {"step", "time"}, e
    assert _steps(path, "plots/state/position") == list(range(steps))
    # one line strip per re-plan, at the step it was planned
    assert ents["world/plan"]["rows"] == replans
    assert _steps(path, "world/plan") == [i * n_exec for i in range(replans)]
    # images, depth and cloud at each re-plan (step 0 being the observed first frame)
    for cam in CAMERAS:
        assert ents[f"world/camera/{cam}"]["static"] >= 2  # extrinsics + pinhole
        for kind in ("rgb", "depth"):
            assert _steps(path, f"world/camera/{cam}/{kind}") == [i * n_exec for i in range(replans)]
    assert ents["world/cloud"]["rows"] == replans
    # the three matches with their template links, and the ground truth, once at step 0
    for m in METHODS:
        assert _steps(path, f"world/keypoints/{m}") == [0]
        assert _steps(path, f"world/keypoints/{m}/links") == [0]
    assert _steps(path, "world/keypoints/gt") == [0]
    assert _steps(path, "episode/outcome") == [steps]
    assert ents["episode/info"]["static"] == 1
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1


def test_rollout_recording_values(session):
    """The logged keypoints, plan and outcome are the real ones (not just present)."""
    row = session["result"]["episodes"][0]
    path = session["dir"] / row["rrd"]
    batches = {c.entity_path.lstrip("/"): c.to_record_batch() for c in RrdReader(path).store().stream()
               if not c.is_static and c.entity_path.lstrip("/") in ("world/keypoints/fine", "world/keypoints/gt",
                                                                     "world/plan", "episode/outcome")}
    kp_cols = {k: [c for c in batches[k].schema.names if c.endswith("Points3D:positions")][0]
               for k in ("world/keypoints/fine", "world/keypoints/gt")}
    fine = np.asarray(batches["world/keypoints/fine"].column(kp_cols["world/keypoints/fine"]).to_pylist()[0])
    gt = np.asarray(batches["world/keypoints/gt"].column(kp_cols["world/keypoints/gt"]).to_pylist()[0])
    assert fine.shape == gt.shape == (9, 3)  # drawer: the cabinet's 9 keypoints
    assert np.linalg.norm(fine - gt, axis=1).max() < 0.10
    strips = batches["world/plan"].column([c for c in batches["world/plan"].schema.names
                                           if c.endswith("LineStrips3D:strips")][0]).to_pylist()
    assert all(len(s) == 1 and len(s[0]) == tiny_config().horizon for s in strips)
    text = batches["episode/outcome"].column([c for c in batches["episode/outcome"].schema.names
                                              if c.endswith("TextLog:text")][0]).to_pylist()
    assert text == [["success"] if row["success"] else [f"failure: {row['reason']}"]]


def test_rollout_writes_partial_results_after_every_episode(session):
    partial, result = session["partial"], session["result"]
    assert [p["complete"] for p in partial] == [False, True]
    assert [len(p["episodes"]) for p in partial] == [1, 2]
    assert partial[0]["summary"]["episodes"] == 1
    assert partial[1] == result and result["complete"] is True
    on_disk = json.loads((session["run"] / "rollouts" / "seen_s7.json").read_text())
    assert on_disk == result
    assert sorted(p.name for p in (session["dir"] / "rollouts" / "r").iterdir()) == \
        ["seen_s7_ep000.rrd", "seen_s7_ep001.rrd"]  # no temp files left


def test_rollout_without_recording_and_with_record_every(session):
    res = rollout_run(session["run"], episodes=1, instances="seen", seed=20, time_limit=6, record=False)
    assert "rrd" not in res["episodes"][0]
    assert not list((session["dir"] / "rollouts" / "r").glob("seen_s20_*"))
    res = rollout_run(session["run"], episodes=1, instances="seen", seed=21, time_limit=4, record_every=2,
                      write=False)
    row = res["episodes"][0]
    assert _steps(session["dir"] / row["rrd"], "world/camera/front/rgb") == list(range(0, row["steps"], 2))


def test_a_closed_loop_recording_shows_the_keypoints_over_time(session, rematch_to_the_end):
    res = rollout_run(session["run"], episodes=1, instances="seen", seed=22, time_limit=20, rematch_every=8,
                      write=False)
    row = res["episodes"][0]
    path = session["dir"] / row["rrd"]
    rematches = [8, 16]  # the drawer has no failure, and a 20-step policy does not open it in 16 steps
    assert row["steps"] == 20 and row["observations"] == 3
    assert _steps(path, "world/keypoints/tracked") == rematches
    assert _steps(path, "world/keypoints/gt") == [0, *rematches]
    # an oracle run re-observes the ground truth: at each re-match both entities hold the same points
    points = {}
    for c in RrdReader(path).store().stream():
        name = c.entity_path.lstrip("/")
        if not c.is_static and name in ("world/keypoints/tracked", "world/keypoints/gt"):
            batch = c.to_record_batch()
            col = [n for n in batch.schema.names if n.endswith("Points3D:positions")][0]
            points.setdefault(name, []).extend(np.asarray(p) for p in batch.column(col).to_pylist())
    assert len(points["world/keypoints/tracked"]) == 2 and len(points["world/keypoints/gt"]) == 3
    for tracked, gt in zip(points["world/keypoints/tracked"], points["world/keypoints/gt"][1:]):
        assert tracked.shape == (9, 3) and np.allclose(tracked, gt, atol=1e-6)


def test_frame_matcher_fine_equals_the_observer():
    """The recorded matches of a source are the keypoints that source's Observer gives the policy."""
    from kdil_studio.features.registry import get_extractor
    from kdil_studio.policy.observe import Observer
    from kdil_studio.replay.matches import FrameMatcher
    from kdil_studio.sim.presets import CLOUD
    from kdil_studio.sim.rollouts import env_frame
    from kdil_studio.sim.world import SimEnv
    from kdil_studio.template.packaged import SHIPPED_DIR

    env = SimEnv("drawer", seed=3, render=True)
    try:
        frame = env_frame(env)
    finally:
        env.close()
    observer = Observer.create(env.roles, "fine", SHIPPED_DIR, CLOUD, get_extractor())
    matches = FrameMatcher(observer.matcher)(frame, env.cameras)
    np.testing.assert_array_equal(matches.positions("fine"), observer(frame, env.cameras))
    assert set(matches.results) == set(METHODS)
    (links,) = matches.links()
    assert links.shape == (8, 2)  # a spanning tree over the 9 keypoints
    assert len(np.unique(links)) == 9


def test_a_failed_recording_leaves_no_file(tmp_path):
    from kdil_studio.replay.record import Recording
    from kdil_studio.sim.cameras import default_cameras

    with pytest.raises(RuntimeError), Recording(tmp_path / "x.rrd", default_cameras()) as rec:
        rec.set_step(0)
        raise RuntimeError("crash mid-episode")
    assert list(tmp_path.iterdir()) == []


def test_demo_recording_logs_every_step_or_decimated(tmp_path):
    from kdil_studio.io import new_file_mode
    from kdil_studio.replay.demo import record_demo

    from kdil_studio.replay.commands import demo_matcher
    from kdil_studio.sim.presets import create_preset_session, seed_templates

    seed_templates(create_preset_session("tiny", "drawer", tmp_path))
    ds = _demo_dataset(tmp_path / "tiny" / "demo.zarr", length=5)
    matcher, workspace = demo_matcher(tmp_path / "tiny")
    assert matcher is not None and workspace is not None
    path = record_demo(ds, 0, tmp_path / "demo.rrd", matcher=matcher, workspace=workspace)
    assert path.stat().st_mode & 0o777 == new_file_mode()  # a plain file's mode, not the temp file's
    ents = _chunks(path)
    assert ents["plots/state/position"]["rows"] == 5 and ents["plots/action/gripper"]["rows"] == 5
    assert ents["world/camera/front/rgb"]["rows"] == 5 and ents["world/camera/side/depth"]["rows"] == 5
    assert ents["world/cloud"]["rows"] == 5 and "world/plan" not in ents
    for m in (*METHODS, "gt"):
        assert _steps(path, f"world/keypoints/{m}") == [0]
    assert _steps(path, "episode/outcome") == [5]
    sparse = record_demo(ds, 0, tmp_path / "sparse.rrd", image_every=4)  # no matcher: no matches logged
    assert "world/keypoints/fine" not in _chunks(sparse)
    assert _steps(sparse, "world/camera/front/rgb") == [0, 4]
    assert _chunks(sparse)["plots/state/rotation"]["rows"] == 5
    with pytest.raises(NotFoundError):
        record_demo(ds, 3, tmp_path / "none.rrd")
    assert not (tmp_path / "none.rrd").exists()


def test_replay_save_resolves_sessions_and_rejects_bad_input(session, tmp_path):
    from kdil_studio.data.dataset import EpisodeDataset
    from kdil_studio.replay.commands import replay

    root, lines = session["root"], []
    out = replay("tiny", episode=1, save=tmp_path / "ep1.rrd", root=root, echo=lines.append)
    assert out.read_bytes() == (session["dir"] / "rollouts" / "r" / "seen_s7_ep001.rrd").read_bytes()
    assert lines == [f"wrote {tmp_path / 'ep1.rrd'}"]
    # --demo on the session's dataset (recorded without cameras: robot, actions and ground truth only)
    demo = replay("tiny", demo=True, episode=1, save=tmp_path / "demo1.rrd", root=root, echo=lines.append)
    length = EpisodeDataset.open(session["dir"] / "drawer_seen.zarr").episode(1).length
    ents = _chunks(demo)
    assert ents["plots/state/position"]["rows"] == ents["world/ee"]["rows"] == length
    assert _steps(demo, "world/keypoints/gt") == [0] and _steps(demo, "episode/outcome") == [length]
    assert not any(e.startswith(("world/camera/front/", "world/cloud")) for e in ents)
    with pytest.raises(NotFoundError, match="no recording of episode 5; episodes: 000, 001"):
        replay("tiny", episode=5, save=tmp_path / "x.rrd", root=root)
    with pytest.raises(NotFoundError):
        replay("nosuch", save=tmp_path / "x.rrd", root=root)
    with pytest.raises(NotFoundError):
        replay(str(tmp_path / "missing.rrd"), save=tmp_path / "x.rrd")
    (tmp_path / "bad.rrd").write_text("not a recording")
    with pytest.raises(FormatError, match="not a Rerun .rrd"):
        replay(str(tmp_path / "bad.rrd"), save=tmp_path / "x.rrd")
    with pytest.raises(InputError):
        replay(str(out), episode=0, save=tmp_path / "x.rrd")
    with pytest.raises(NotFoundError, match="no dataset"):
        replay("tiny", demo=True, dataset="nosuch", save=tmp_path / "x.rrd", root=root)
    assert not (tmp_path / "x.rrd").exists()


def test_cli_replay_errors_are_one_line(session, tmp_path, monkeypatch, capsys):
    import sys

    from kdil_studio.cli import main

    (tmp_path / "bad.rrd").write_bytes(b"\0" * 64)
    monkeypatch.setattr(sys, "argv", ["kdil-studio", "replay", str(tmp_path / "bad.rrd"), "--save", str(tmp_path / "o.rrd")])
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err


def test_web_viewer_answers_on_its_port_then_stops(session):
    from kdil_studio.replay.viewer import HOST, open_viewer

    path = session["dir"] / session["result"]["episodes"][0]["rrd"]
    with socket.socket() as s:
        s.bind((HOST, 0))
        port = s.getsockname()[1]
    viewer = open_viewer(path, web=True, port=port, browser=False)
    try:
        assert viewer.url.startswith(f"http://{HOST}:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A")
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(f"http://{HOST}:{port}/", timeout=5) as response:
            assert response.status == 200 and b"Rerun" in response.read()
        with pytest.raises(KdilError, match="in use"):
            open_viewer(path, web=True, port=port, browser=False)
    finally:
        viewer.close()
    assert viewer.process.poll() is not None
    with pytest.raises(ConnectionRefusedError), socket.create_connection((HOST, port), timeout=2):
        pass  # nothing listens there any more
    open_viewer(path, web=True, port=port, browser=False).close()  # and the port can be served again


def test_a_run_observes_with_its_own_templates_and_refuses_another_matching_version(tmp_path, monkeypatch):
    """A run copies its templates (run.json: their sha256): editing the session's templates later
    changes nothing for it; a tampered copy, or a run of another matching version, is refused."""
    from kdil_studio.matching import pipeline
    from kdil_studio.policy import run as runmod
    from kdil_studio.session.templates import file_hash
    from kdil_studio.sim.presets import create_preset_session, seed_templates

    sess = create_preset_session("tiny", "drawer", tmp_path)
    seed_templates(sess)
    _demo_dataset(tmp_path / "tiny" / "drawer_seen.zarr", length=6, success=True)
    run = train_session("tiny", obs="top1", steps=2, root=tmp_path, config=tiny_config(), run="t")
    info = json.loads((run / "run.json").read_text())
    session_file = sess.templates_dir / "drawer.json"
    assert info["templates"] == {"drawer": file_hash(session_file)} == {"drawer": file_hash(run / "templates" /
                                                                                            "drawer.json")}
    assert info["matching_version"] == pipeline.VERSION

    def go(**kw):
        return rollout_run(run, episodes=1, seed=5, time_limit=2, record=False, write=False, **kw)

    assert go()["summary"]["episodes"] == 1
    edited = json.loads(session_file.read_text())
    edited["name"] += "-edited"
    session_file.write_text(json.dumps(edited))
    assert go()["summary"]["episodes"] == 1  # the run's own copy is what it observes with
    with pytest.raises(InputError, match="cannot resume .*templates"):
        train_session("tiny", obs="top1", steps=4, root=tmp_path, config=tiny_config(), run="t", resume=True)

    monkeypatch.setattr(runmod, "MATCHING_VERSION", pipeline.VERSION + 1)
    with pytest.raises(InputError, match=f"matching v{pipeline.VERSION}, this code matches with "
                                         f"v{pipeline.VERSION + 1}.*--allow-changed-matching"):
        go()
    assert go(allow_changed_matching=True)["summary"]["episodes"] == 1
    monkeypatch.undo()

    copy = run / "templates" / "drawer.json"
    copy.write_text(copy.read_text().replace('"drawer"', '"drawer2"', 1))
    with pytest.raises(FormatError, match="template is missing or changed"):
        go()
    cli = subprocess.run([sys.executable, "-m", "kdil_studio.cli", "rollout", str(run), "--episodes", "1"],
                         capture_output=True, text=True, timeout=300)
    assert cli.returncode == 2 and "Traceback" not in cli.stderr
    (line,) = cli.stderr.strip().splitlines()
    assert line.startswith("error: ") and "template is missing or changed" in line
