"""``bench closed-loop --quick`` trains a tiny mug policy and runs open and closed loop, with and without the push."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_push_moves_the_main_object_within_the_bounds():
    from kdil_studio.bench.closed_loop import ClosedLoopConfig, push_once
    from kdil_studio.sim.world import SimEnv

    cfg = ClosedLoopConfig()
    for seed in range(4):
        env = SimEnv("tool", seed=seed)
        try:
            before = env.body_pose("tool")
            hook = push_once(seed, cfg)
            hook(8, env)
            after = env.body_pose("tool")
            hook(16, env)  # once only
            again = env.body_pose("tool")
        finally:
            env.close()
        shift = np.linalg.norm(after[:2, 3] - before[:2, 3])
        turn = np.degrees(np.arccos(np.clip(before[:3, 0] @ after[:3, 0], -1, 1)))
        assert 0.045 <= shift <= 0.105 and turn <= 46
        assert np.allclose(again, after, atol=2e-3)


def test_quick_closed_loop_bench(tmp_path, rematch_to_the_end):
    from kdil_studio.cli import app

    out = tmp_path / "cl.json"
    res = CliRunner().invoke(app, ["bench", "closed-loop", "--quick", "--root", str(tmp_path), "--json", str(out)])
    assert res.exit_code == 0, res.output
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert [(r["task"], r["mode"], r["perturbed"]) for r in rows] == [
        ("mug", m, p) for p in (False, True) for m in ("open", "closed")]
    for r in rows:
        assert r["trials"] == 2 and 0 <= r["successes"] <= 2 and sum(r["reasons"].values()) == 2
        # open loop observes once per episode; closed loop again at every re-plan until the episode stops
        if r["mode"] == "open":
            assert r["observations"] == 2
        else:
            assert r["rematch_every"] == 8 and r["observations"] >= 2 * 2
    assert set(result["goal"]["mug"]) == {"closed_pushed", "open_pushed_low", "no_loss_still"}
    assert "closed" in res.output and "pushed" in res.output


def test_closed_loop_holds_the_keypoints_from_the_grasp_on():
    """Re-matches are due every N steps while the gripper is open; once it has closed (below
    GRASP_FRACTION of its first width) the keypoints are held to the end, even if it opens again."""
    from kdil_studio.policy.rollout import GRASP_FRACTION, GRIPPER, EpisodePlanner

    class Zero:
        def predict_action(self, keypoints, state, progress, seed=0):
            return np.zeros((20, 10), np.float32)

    def state(width: float) -> np.ndarray:
        s = np.zeros(10, np.float32)
        s[GRIPPER] = width
        return s

    closed_loop = EpisodePlanner(Zero(), 100.0, rematch_every=8)
    kp = np.zeros((4, 3), np.float32)
    due = []
    for step, width in ((0, 0.085), (8, 0.085), (16, 0.085 * GRASP_FRACTION + 1e-4), (24, 0.085 * GRASP_FRACTION - 1e-4),
                        (32, 0.085), (40, 0.085)):
        due.append(closed_loop.due(step, state(width)))
        if due[-1]:
            closed_loop.observe(step, kp)
        closed_loop.plan(step, state(width))
    assert due == [True, True, True, False, False, False]
    assert closed_loop.held and closed_loop.rematch_at is None and closed_loop.observations == 3
    open_loop = EpisodePlanner(Zero(), 100.0)
    assert open_loop.due(0, state(0.085))
    open_loop.observe(0, kp)
    assert [open_loop.due(s, state(w)) for s, w in ((8, 0.085), (16, 0.02))] == [False, False]
    assert not open_loop.held
