"""``bench policy --quick`` records, trains and rolls out for real, and a rerun reuses it all."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from kdil_studio.bench.policy import (PolicyBenchConfig, chunk_gflop, format_latency, format_tables, latency,
                                      make_config, quick_config, run)
from kdil_studio.errors import InputError, NotFoundError
from kdil_studio.policy.checkpoint import load_policy


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_quick_bench_trains_rolls_out_and_resumes(tmp_path):
    cfg = quick_config()
    lines: list[str] = []
    result = run(cfg, root=tmp_path, session="b", echo=lines.append)

    rows = result["rows"]
    assert [(r["obs"], r["split"]) for r in rows] == [(o, s) for o in cfg.obs for s in ("seen", "unseen")]
    for r in rows:
        assert r["task"] == "mug" and r["demos"] == 3
        assert r["trials"] == (cfg.seen_trials if r["split"] == "seen" else cfg.unseen_trials)
        assert 0 <= r["successes"] <= r["trials"]
        assert sum(r["reasons"].values()) == r["trials"]
    assert [(r["demos"], r["split"]) for r in result["efficiency"]] == [(2, "seen"), (2, "unseen")]
    assert result["train_minutes"] > 0 and result["inference_ms"] > 0
    session = tmp_path / "b" / "mug"  # the mug task's bench session
    assert len(json.loads((session / "runs" / "mug_fine_d2_s0" / "run.json").read_text())["episodes"]) == 2
    for obs in cfg.obs:
        ckpt = session / "runs" / f"mug_{obs}_d3_s0" / "checkpoints" / "latest.pt"
        assert ckpt.exists()
        # the coaster (the first five keypoints of every source) reaches the policy in a canonical yaw
        saved = json.loads((ckpt.parent.parent / "config.json").read_text())["config"]
        assert saved["yaw_symmetric"] == [[1, 0, 2, 3, 4]]
    table = format_tables(result)
    assert "Table I" in table and "Table II" in table and "(16/20)" in table  # the paper's mug figure beside ours

    # everything is reused: no training, same rollout results
    again = run(cfg, root=tmp_path, session="b", echo=lines.append)
    assert again["train_minutes"] == result["train_minutes"]  # read from the runs' metrics, not re-measured
    assert set(again["train_minutes_per_run"]) == {f"mug_{o}_d3_s0" for o in cfg.obs} | {"mug_fine_d2_s0"}
    assert [r["successes"] for r in again["rows"]] == [r["successes"] for r in rows]
    assert any("reused" in line for line in lines)

    # the standalone chunk latency of a trained run, with the host's load beside it
    import torch

    threads = torch.get_num_threads()
    # (eager only: the ONNX runtime's 20-step export takes a minute; tests/test_policy_onnx.py times both)
    lat = latency(session / "runs" / "mug_fine_d3_s0", repeats=5, threads=2, runtimes=("torch",))
    row = lat["runtimes"]["torch"]
    assert 0 < row["p10_ms"] <= row["median_ms"] <= row["p90_ms"] and lat["repeats"] == 5
    assert lat["threads"] == 2 and torch.get_num_threads() == threads  # restored
    assert lat["met"] == row["met"] == (row["median_ms"] <= 30.0) and lat["load_avg_1min"] >= 0
    assert "goal <= 30 ms" in format_latency(lat) and "load average" in format_latency(lat)
    # the work per chunk: every conv and linear layer of all denoising steps, counted here by hooks
    policy, _ = load_policy(session / "runs" / "mug_fine_d3_s0")
    macs = []

    def count(module, inputs, output):
        x = inputs[0]
        if isinstance(module, torch.nn.ConvTranspose1d):  # one weight product per input position
            macs.append(module.weight.numel() * x.shape[0] * x.shape[-1])
        elif isinstance(module, torch.nn.Conv1d):  # one per output position
            macs.append(module.weight.numel() * output.shape[0] * output.shape[-1])
        else:
            macs.append(module.weight.numel() * x.numel() // x.shape[-1])

    for module in policy.modules():
        if isinstance(module, (torch.nn.Conv1d, torch.nn.ConvTranspose1d, torch.nn.Linear)):
            module.register_forward_hook(count)
    assert chunk_gflop(policy) == pytest.approx(2 * sum(macs) / 1e9, rel=1e-9)
    n_convs = sum(isinstance(m, (torch.nn.Conv1d, torch.nn.ConvTranspose1d)) for m in policy.modules())
    assert len(macs) > n_convs * policy.config.num_inference_steps  # every step was counted
    assert lat["gflop_per_chunk"] == pytest.approx(2 * sum(macs) / 1e9, rel=1e-9)
    assert row["gflops"] == pytest.approx(lat["gflop_per_chunk"] / (row["median_ms"] / 1000))
    assert "GFLOP per chunk" in format_latency(lat)
    with pytest.raises(NotFoundError):
        latency(tmp_path / "no-such-run")
    with pytest.raises(InputError, match="--repeats"):
        latency(session / "runs" / "mug_fine_d3_s0", repeats=0)

    # a run of another configuration in the same session is refused, not silently reused
    with pytest.raises(InputError, match="another configuration"):
        run(PolicyBenchConfig(**{**cfg.__dict__, "steps": 61}), root=tmp_path, session="b", echo=lines.append)


def test_make_config_overrides_and_errors():
    cfg = make_config(tasks="drawer,tool", steps=10, down_dims="32,64", seen_trials=3)
    assert cfg.tasks == ("drawer", "tool") and cfg.demos == {"drawer": 20, "tool": 20}
    assert cfg.steps == 10 and cfg.seen_trials == 3 and cfg.policy.down_dims == (32, 64)
    assert make_config(quick=True, tasks="drawer").demos == {"drawer": 3}
    assert make_config(efficiency=False).efficiency_demos == ()
    assert make_config(obs="fine,oracle").obs == ("fine", "oracle")
    assert make_config(augment=False, lr=1e-3).policy.augment is False
    assert make_config(augment=False, lr=1e-3).policy.lr == 1e-3
    assert make_config(ema=True).policy.use_ema and not make_config().policy.use_ema
    assert make_config(seed=2).seed == 2 and make_config().seed == 0
    for bad in (dict(tasks="cup"), dict(down_dims="a,b"), dict(steps=0), dict(obs="depth"), dict(lr=0.0),
                dict(seed=-1)):
        with pytest.raises(InputError):
            make_config(**bad)


def test_cli_bad_option_is_one_line():
    from kdil_studio.cli import app

    res = CliRunner().invoke(app, ["bench", "policy", "--tasks", "cup"], standalone_mode=False)
    assert isinstance(res.exception, InputError) and "--tasks" in str(res.exception)
