"""The action chunk exported to ONNX and run by ONNX Runtime equals the eager policy's.

Tiny networks with 2 denoising steps keep the exports to seconds (20 steps unroll into
a graph ten times larger that takes about a minute to export).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from kdil_studio.errors import InputError
from kdil_studio.policy.config import tiny_config
from kdil_studio.policy.dataset import from_arrays
from kdil_studio.policy.checkpoint import load_policy
from kdil_studio.policy.diffusion import KeypointDiffusionPolicy
from kdil_studio.policy.onnx_chunk import OnnxChunkPolicy, cached_chunk, export_chunk, graph_key
from kdil_studio.policy.train import train


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _policy(seed: int = 0) -> KeypointDiffusionPolicy:
    torch.manual_seed(seed)
    return KeypointDiffusionPolicy(tiny_config(down_dims=(16, 32), step_embed_dim=16, n_keypoints=4,
                                               num_inference_steps=2)).eval()


def test_the_onnx_chunk_equals_the_eager_chunk(tmp_path):
    policy = _policy()
    # normalizers away from identity, so that the graph must carry them
    policy.obs_normalizer.fit(torch.randn(50, policy.config.obs_dim) * 3 + 1)
    policy.action_normalizer.fit(torch.randn(50, 10) * 0.2)
    onnx_policy = OnnxChunkPolicy(policy, export_chunk(policy, tmp_path / "chunk.onnx"))
    assert onnx_policy.config is policy.config
    rng = np.random.default_rng(0)
    chunks = []
    for seed in range(3):
        kp, st = rng.normal(size=(4, 3)), rng.normal(size=10)
        want = policy.predict_action(kp, st, 0.25 * seed, seed=seed)
        got = onnx_policy.predict_action(kp, st, 0.25 * seed, seed=seed)
        assert got.shape == (20, 10) and got.dtype == np.float32
        # float32 rounding of another kernel library: 1e-6 on chunks of magnitude 1
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
        chunks.append(got)
    assert np.abs(chunks[0] - chunks[1]).max() > 1e-2  # inputs and seeds reach the graph
    with pytest.raises(InputError, match="keypoints"):
        onnx_policy.predict_action(np.zeros((3, 3)), np.zeros(10), 0.0)


def test_the_graph_is_exported_once_per_weights(tmp_path, monkeypatch):
    from kdil_studio.policy import onnx_chunk

    policy, other = _policy(0), _policy(1)
    messages: list[str] = []
    path = cached_chunk(policy, tmp_path / "onnx", messages.append)
    assert path.name == f"chunk-{graph_key(policy)}.onnx" and len(messages) == 1
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]  # no temporary files left
    assert graph_key(other) != graph_key(policy)

    def no_export(*args):
        raise AssertionError("exported again")

    monkeypatch.setattr(onnx_chunk, "export_chunk", no_export)
    assert cached_chunk(policy, tmp_path / "onnx", messages.append) == path and len(messages) == 1
    with pytest.raises(AssertionError, match="exported again"):
        cached_chunk(other, tmp_path / "onnx")
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]  # a failed export leaves nothing
    (tmp_path / "file").write_text("")
    with pytest.raises(InputError, match="cannot write the ONNX graph"):
        cached_chunk(other, tmp_path / "file" / "onnx")


def test_load_policy_and_latency_run_both_runtimes(tmp_path):
    from kdil_studio.bench.policy import format_latency, latency

    T = 12
    s = np.linspace(0, 1, T, dtype=np.float32)[:, None]
    states = np.concatenate([0.1 * np.hstack([s, s, s]), np.tile([1, 0, 0, 0, 1, 0], (T, 1)), 0.08 * s], axis=1)
    ep = from_arrays(np.eye(4, 3, dtype=np.float32), states.astype(np.float32), states.astype(np.float32))
    cfg = tiny_config(down_dims=(16, 32), step_embed_dim=16, num_inference_steps=2, checkpoint_every=10**6)
    train([ep], cfg, steps=5, seed=0, run_dir=tmp_path / "run")
    policy, info = load_policy(tmp_path / "run", runtime="onnx")
    assert isinstance(policy, OnnxChunkPolicy) and info["mean_length"] == float(T)
    assert len(list((tmp_path / "run" / "checkpoints" / "onnx").glob("chunk-*.onnx"))) == 1
    with pytest.raises(InputError, match="--runtime"):
        load_policy(tmp_path / "run", runtime="tensorrt")

    lat = latency(tmp_path / "run", repeats=3, threads=1)
    assert set(lat["runtimes"]) == {"torch", "onnx"} and lat["threads"] == 1
    for row in lat["runtimes"].values():
        assert 0 < row["p10_ms"] <= row["median_ms"] <= row["p90_ms"]
        assert row["met"] == (row["median_ms"] <= 30.0)
    assert lat["met"] == any(row["met"] for row in lat["runtimes"].values())
    assert lat["max_abs_diff"] < 1e-5
    text = format_latency(lat)
    assert "torch" in text and "onnx" in text and "differ by at most" in text
    only = latency(tmp_path / "run", repeats=2, runtimes=("torch",))
    assert set(only["runtimes"]) == {"torch"} and "max_abs_diff" not in only
    with pytest.raises(InputError, match="--runtime"):
        latency(tmp_path / "run", runtimes=("jax",))


def test_missing_onnxruntime_is_a_one_line_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(InputError, match=r"needs onnxruntime: pip install 'kdil-studio\[onnx\]'"):
        OnnxChunkPolicy(_policy(), tmp_path / "absent.onnx")
    monkeypatch.setitem(sys.modules, "onnxscript", None)
    with pytest.raises(InputError, match="onnxscript is missing"):
        export_chunk(_policy(), tmp_path / "chunk.onnx")
    assert not (tmp_path / "chunk.onnx").exists()
