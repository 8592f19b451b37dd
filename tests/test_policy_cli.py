"""train_session / rollout_run on a tiny drawer session (the drawer preset), and an observer on a rendered frame."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from kdil_studio.policy.config import tiny_config
from kdil_studio.policy.train_session import train_session
from kdil_studio.sim.rollouts import rollout_run, summary_table


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def session_root(tmp_path_factory):
    from kdil_studio.data.dataset import EpisodeDataset
    from kdil_studio.sim.experts import run_expert_episode

    from kdil_studio.sim.presets import create_preset_session

    root = tmp_path_factory.mktemp("sessions")
    create_preset_session("tiny", "drawer", root)
    demos = [run_expert_episode("drawer", seed=s, render=False) for s in range(2)]
    ds = EpisodeDataset.create(root / "tiny" / "drawer_seen.zarr", demos[0].cameras)
    for d in demos:
        ds.append(d)
    return root


def _losses(run_dir):
    return [json.loads(ln)["loss"] for ln in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_train_resume_and_rollout(session_root):
    cfg = tiny_config(log_every=1, checkpoint_every=10)
    steps: list[int] = []
    run = train_session("tiny", obs="oracle", steps=20, seed=3, root=session_root, config=cfg,
                        run="full", progress=lambda stage, done, total, info: steps.append(done))
    assert run == session_root / "tiny" / "runs" / "full"
    for name in ("config.json", "run.json", "normalizer.json", "metrics.jsonl", "checkpoints/latest.pt"):
        assert (run / name).exists(), name
    assert steps[-1] == 20
    full = _losses(run)
    assert len(full) == 20 and all(np.isfinite(full))

    # interrupted after 10 steps (the progress callback raises), then --resume
    class Stop(Exception):
        pass

    def stop_at_10(stage, done, total, info):
        if stage == "train" and done == 10:
            raise Stop

    with pytest.raises(Stop):
        train_session("tiny", obs="oracle", steps=20, seed=3, root=session_root, config=cfg,
                      run="cut", progress=stop_at_10)
    part = train_session("tiny", obs="oracle", steps=20, seed=3, root=session_root, config=cfg,
                         run="cut", resume=True)
    assert _losses(part) == pytest.approx(full, rel=0, abs=0)
    # the checkpoints' first-chunk errors (steps 10 and 20) agree too: measuring them draws
    # from no training generator
    fits = [[{k: v for k, v in r.items() if k != "elapsed_s"} for r in map(json.loads, ln)]
            for ln in ((d / "metrics.jsonl").read_text().splitlines() for d in (run, part))]
    assert [r["step"] for r in fits[0] if "t0_pos_mm" in r] == [10, 20]
    assert fits[0] == fits[1]

    res = rollout_run(run, episodes=1, instances="seen", seed=7, time_limit=16)
    (row,) = res["episodes"]
    assert set(row) >= {"success", "steps", "reason"}
    assert 1 <= row["steps"] <= 16 and isinstance(row["success"], bool)
    assert res["summary"]["episodes"] == 1
    assert (run / "rollouts" / "seen_s7.json").exists()
    assert "success" in summary_table(res)
    assert res["runtime"] == "torch"


def test_rollout_on_the_onnx_runtime(session_root):
    """The same episode executed with ONNX Runtime chunks (a 2-step sampler keeps the export short)."""
    run = train_session("tiny", obs="oracle", steps=5, seed=3, root=session_root,
                        config=tiny_config(num_inference_steps=2, checkpoint_every=10**6), run="onnx")
    said: list[str] = []
    res = rollout_run(run, episodes=1, instances="seen", seed=7, time_limit=16, record=False, write=False,
                      runtime="onnx", echo=said.append)
    assert res["runtime"] == "onnx" and len(said) == 1 and "exporting" in said[0]
    (row,) = res["episodes"]
    assert 1 <= row["steps"] <= 16 and isinstance(row["success"], bool)
    # the graph is cached beside the checkpoint: a second rollout exports nothing
    rollout_run(run, episodes=1, instances="seen", seed=7, time_limit=16, record=False, write=False,
                runtime="onnx", echo=said.append)
    assert len(said) == 1


def test_observe_fine_on_a_rendered_frame():
    from kdil_studio.features.registry import get_extractor
    from kdil_studio.policy.observe import Observer
    from kdil_studio.sim.presets import CLOUD
    from kdil_studio.sim.rollouts import observe_env
    from kdil_studio.sim.world import SimEnv
    from kdil_studio.template.packaged import SHIPPED_DIR

    env = SimEnv("drawer", seed=3, render=True)
    try:
        kp = observe_env(env, Observer.create(env.roles, "fine", SHIPPED_DIR, CLOUD, get_extractor()))
        gt = env.keypoints_gt()[0]
    finally:
        env.close()
    assert kp.shape == gt.shape and kp.dtype == np.float32 and np.all(np.isfinite(kp))
    assert np.linalg.norm(kp - gt, axis=1).max() < 0.10


def test_max_demos_and_device_are_checked(session_root):
    from kdil_studio.errors import InputError, NotFoundError

    cfg = tiny_config(checkpoint_every=10)
    run = train_session("tiny", obs="oracle", steps=2, seed=0, root=session_root, config=cfg,
                        run="one", max_demos=1)
    assert json.loads((run / "run.json").read_text())["episodes"] == [{"dataset": "drawer_seen.zarr", "episode": 0}]
    with pytest.raises(NotFoundError, match="fewer than the 5"):
        train_session("tiny", obs="oracle", steps=2, root=session_root, config=cfg, run="five", max_demos=5)
    with pytest.raises(InputError, match="--demos"):
        train_session("tiny", obs="oracle", steps=2, root=session_root, config=cfg, run="zero", max_demos=0)
    with pytest.raises(InputError, match="--device"):
        train_session("tiny", obs="oracle", steps=2, root=session_root, config=cfg, run="tpu", device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="no CUDA device"):
            train_session("tiny", obs="oracle", steps=2, root=session_root, config=cfg, run="gpu",
                          device="cuda")
    assert not (session_root / "tiny" / "runs" / "tpu").exists()  # refused before anything is written
    # rollout counts are checked before any episode runs
    for kwargs, option in (({"episodes": 0}, "--episodes"), ({"time_limit": 0}, "--time-limit")):
        with pytest.raises(InputError, match=option):
            rollout_run(run, **{"episodes": 1, **kwargs})
    assert not (run / "rollouts").exists()


def test_a_damaged_run_is_refused_in_one_line(session_root, tmp_path):
    """A run.json that is not JSON, lacks a field or names an unknown source, and a truncated
    checkpoint, each give a FormatError naming the file (and one `error:` line on the CLI)."""
    import shutil
    import subprocess
    import sys

    from kdil_studio.errors import FormatError

    good = train_session("tiny", obs="oracle", steps=2, seed=0, root=session_root,
                         config=tiny_config(checkpoint_every=10), run="damaged-src")
    info = json.loads((good / "run.json").read_text())
    cases = {"not-json": ("run.json", "{task", "not valid JSON"),
             "v1": ("run.json", json.dumps({"task": "drawer", "obs": "oracle", "roles": ["drawer"]}), "version 1"),
             "no-task": ("run.json", json.dumps({k: v for k, v in info.items() if k != "task"}), "missing task"),
             "bad-obs": ("run.json", json.dumps({**info, "obs": "nope"}), "obs 'nope'"),
             "truncated": ("checkpoints/latest.pt", None, "not a readable policy checkpoint")}
    for name, (file, text, needle) in cases.items():
        run = tmp_path / name
        shutil.copytree(good, run)
        target = run / file
        if text is None:
            target.write_bytes(target.read_bytes()[:1000])
        else:
            target.write_text(text)
        with pytest.raises(FormatError, match=needle):
            rollout_run(run, episodes=1, record=False, write=False)
    result = subprocess.run([sys.executable, "-m", "kdil_studio.cli", "rollout", str(tmp_path / "truncated"),
                             "--episodes", "1", "--no-record"], capture_output=True, text=True, timeout=300)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.stderr + result.stdout and "latest.pt" in lines[0]
    assert "rollouts" not in result.stdout  # no progress bar is drawn for a run that was refused
