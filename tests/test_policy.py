"""Keypoint diffusion policy: normalizer, augmentation, overfitting, resume, end-to-end.

All tests run single-threaded with tiny networks (the full (256, 512) U-Net is only
timed in the latency benchmark, not here).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from kdil_studio.errors import FormatError, InputError
from kdil_studio.geometry.transforms import random_rotation, rotation_from_6d, rotation_to_6d
from kdil_studio.policy.augment import augment_batch, sample_rigid, transform_points, transform_poses
from kdil_studio.policy.config import PolicyConfig, tiny_config
from kdil_studio.policy.dataset import WindowSampler, from_arrays, oracle_episode
from kdil_studio.policy.checkpoint import load_policy
from kdil_studio.policy.diffusion import KeypointDiffusionPolicy
from kdil_studio.policy.normalizer import Normalizer
from kdil_studio.policy.checkpoint import CHECKPOINT_FORMAT, read_checkpoint
from kdil_studio.policy.train import train


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    rots = np.stack([random_rotation(rng) for _ in range(n)])
    pos = rng.uniform(-0.5, 0.5, size=(n, 3))
    width = rng.uniform(0.0, 0.08, size=(n, 1))
    return np.concatenate([pos, rotation_to_6d(rots), width], axis=1).astype(np.float32)


def _synthetic_episode(rng: np.random.Generator, T: int = 30, K: int = 4):
    kp = rng.uniform(-0.3, 0.3, size=(K, 3)).astype(np.float32)
    s = np.linspace(0, 1, T)[:, None]
    states = np.zeros((T, 10), np.float32)
    states[:, :3] = kp[0] + 0.1 * np.hstack([np.cos(3 * s), np.sin(3 * s), s])
    states[:, 3:9] = rotation_to_6d(np.eye(3))
    states[:, 9] = 0.08 * (s[:, 0] < 0.5)
    actions = np.concatenate([states[1:], states[-1:]])
    return from_arrays(kp, states, actions)


# ---------------------------------------------------------------------- normalizer
def test_normalizer_round_trip_and_state_dict():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 6)).astype(np.float32) * np.array([1, 10, 0.01, 3, 1, 1], np.float32)
    x[:, 4] = 0.25  # a constant dimension
    norm = Normalizer(6).fit(x)
    y = norm.normalize(torch.from_numpy(x))
    assert float(y.min()) >= -1 - 1e-6 and float(y.max()) <= 1 + 1e-6
    assert np.allclose(y[:, [0, 1, 2, 3, 5]].min(0).values.numpy(), -1, atol=1e-5)
    assert np.allclose(y[:, [0, 1, 2, 3, 5]].max(0).values.numpy(), 1, atol=1e-5)
    assert float(y[:, 4].abs().max()) < 1e-6  # constant dim maps to 0, no blow-up
    off = torch.from_numpy(x[:2].copy())
    off[:, 4] += 1e-3  # a constant seen 1 mm off at execution stays 1e-3 off (DP), not 20
    assert torch.allclose(norm.normalize(off)[:, 4], torch.full((2,), 1e-3), atol=1e-6)
    pinned = Normalizer(6).fit(x, pin_constants=True)  # an output: any prediction stays at the constant
    assert torch.allclose(pinned.unnormalize(torch.ones(1, 6))[0, 4], torch.tensor(0.25), atol=1e-4)
    assert torch.equal(pinned.normalize(torch.from_numpy(x))[:, [0, 1, 2, 3, 5]], y[:, [0, 1, 2, 3, 5]])
    back = norm.unnormalize(y).numpy()
    assert np.abs(back - x).max() < 1e-5 * max(1.0, np.abs(x).max())
    other = Normalizer(6)
    other.load_state_dict(norm.state_dict())
    assert bool(other.fitted)
    assert torch.equal(other.normalize(torch.from_numpy(x)), y)
    with pytest.raises(InputError):
        Normalizer(2).fit(np.array([[0.0, np.nan]]))


# ---------------------------------------------------------------------- augmentation
def test_augmentation_is_one_consistent_rigid_transform():
    rng = np.random.default_rng(1)
    B, K, H = 64, 5, 20
    kp = rng.uniform(-0.4, 0.4, size=(B, K, 3)).astype(np.float32)
    state = _random_poses(rng, B)
    actions = _random_poses(rng, B * H).reshape(B, H, 10)
    R, t = sample_rigid(np.random.default_rng(2), B, 0.2, 30.0, kp.mean(1))
    # rotations are proper, about z only, within +-30 deg
    assert np.allclose(np.einsum("bji,bjk->bik", R, R), np.eye(3), atol=1e-6)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-6)
    assert np.allclose(R[:, 2], [0, 0, 1]) and np.allclose(R[:, :, 2], [0, 0, 1])
    assert np.degrees(np.abs(np.arctan2(R[:, 1, 0], R[:, 0, 0]))).max() <= 30.0 + 1e-4
    kp2 = transform_points(R, t, kp)
    ac2 = transform_poses(R, t, actions)
    st2 = transform_poses(R, t, state[:, None])[:, 0]
    # action positions relative to keypoints: rotated by R, i.e. unchanged in the object frame
    rel0 = actions[:, :, None, :3] - kp[:, None, :, :]
    rel1 = ac2[:, :, None, :3] - kp2[:, None, :, :]
    assert np.abs(np.einsum("bij,bhkj->bhki", R, rel0) - rel1).max() < 1e-5
    assert np.abs(np.linalg.norm(rel0, axis=-1) - np.linalg.norm(rel1, axis=-1)).max() < 1e-5
    # converting the transformed state equals transforming the pose
    rot0, rot1 = rotation_from_6d(state[:, 3:9]), rotation_from_6d(st2[:, 3:9])
    assert np.abs(rot1 - R @ rot0).max() < 1e-5
    assert np.abs(st2[:, :3] - (np.einsum("bij,bj->bi", R, state[:, :3]) + t)).max() < 1e-6
    # 6D columns stay orthonormal; gripper untouched
    c1, c2 = ac2[..., 3:6], ac2[..., 6:9]
    assert np.abs(np.linalg.norm(c1, axis=-1) - 1).max() < 1e-5 and np.abs((c1 * c2).sum(-1)).max() < 1e-5
    assert np.array_equal(ac2[..., 9], actions[..., 9]) and np.array_equal(st2[:, 9], state[:, 9])
    # the keypoint centroid (the pivot) moves by at most the translation range
    assert np.abs(kp2.mean(1) - kp.mean(1)).max() <= 0.2 + 1e-5
    # augment_batch: the same transform for keypoints, state and actions of each sample
    kp3, st3, ac3 = augment_batch(np.random.default_rng(3), kp, state, actions)
    d0 = np.linalg.norm(np.concatenate([kp, state[:, None, :3], actions[..., :3]], 1)[:, :, None]
                        - np.concatenate([kp, state[:, None, :3], actions[..., :3]], 1)[:, None], axis=-1)
    d1 = np.linalg.norm(np.concatenate([kp3, st3[:, None, :3], ac3[..., :3]], 1)[:, :, None]
                        - np.concatenate([kp3, st3[:, None, :3], ac3[..., :3]], 1)[:, None], axis=-1)
    assert np.abs(d0 - d1).max() < 1e-5
    assert not np.allclose(kp3, kp)


def test_window_sampler_progress_and_padding():
    ep = _synthetic_episode(np.random.default_rng(0), T=30)
    s = WindowSampler([ep], horizon=20)
    w = s.window(25)
    assert w["progress"] == pytest.approx(25 / 30)
    assert np.array_equal(w["actions"][:5], ep.actions[25:30])
    assert np.array_equal(w["actions"][5:], np.repeat(ep.actions[-1:], 15, axis=0))
    assert np.array_equal(w["keypoints"], ep.keypoints) and np.array_equal(w["state"], ep.states[25])
    assert s.mean_length == 30.0


# ---------------------------------------------------------------------- training
def _chunk_position_error_mm(policy, ep) -> float:
    """Mean over windows of the mean TCP-position error (mm) of a predicted chunk vs the demo."""
    H = policy.config.horizon
    padded = np.concatenate([ep.actions, np.repeat(ep.actions[-1:], H, axis=0)])
    errs = []
    for t in range(ep.length):
        pred = policy.predict_action(ep.keypoints, ep.states[t], t / ep.length, seed=t)
        errs.append(np.linalg.norm(pred[:, :3] - padded[t:t + H, :3], axis=1).mean())
    return 1000.0 * float(np.mean(errs))


# Epsilon-prediction diffusion converges slowly: measured on the synthetic demo below with
# the (32, 64) U-Net, 1 thread: 1000 steps -> ~35 mm (untrained ~100 mm); 3000 steps
# (~2 min) -> 9.9 mm. The quick test checks clear learning; KDIL_SLOW_TESTS=1 runs the
# full reproduction (< 15 mm).
SLOW = bool(int(__import__("os").environ.get("KDIL_SLOW_TESTS", "0")))


def test_overfit_one_demonstration_reproduces_its_actions(tmp_path):
    T, steps, limit_mm = (30, 3000, 15.0) if SLOW else (12, 1000, 50.0)
    ep = _synthetic_episode(np.random.default_rng(0), T=T)
    cfg = tiny_config(augment=False, batch_size=32 if SLOW else 16, lr=1e-3 if SLOW else 2e-3,
                      warmup_steps=20, log_every=50, checkpoint_every=10**6)
    untrained = KeypointDiffusionPolicy(cfg.replace(n_keypoints=ep.keypoints.shape[0]))
    train([ep], cfg, steps=steps, seed=0, run_dir=tmp_path)
    policy, info = load_policy(tmp_path)
    assert info["mean_length"] == float(T)
    # normalizers came back from the checkpoint, not defaults
    assert bool(policy.action_normalizer.fitted) and bool(policy.obs_normalizer.fitted)
    for name in ("obs_normalizer", "action_normalizer"):
        getattr(untrained, name).load_state_dict(getattr(policy, name).state_dict())
    err, base = _chunk_position_error_mm(policy, ep), _chunk_position_error_mm(untrained, ep)
    print(f"overfit {steps} steps: chunk position error {err:.1f} mm (untrained {base:.1f} mm)")
    assert err < limit_mm and err < 0.5 * base, f"position error {err:.1f} mm (untrained {base:.1f} mm)"


def test_resume_gives_the_same_loss_sequence(tmp_path):
    rng = np.random.default_rng(0)
    eps = [_synthetic_episode(rng, T=25) for _ in range(2)]
    cfg = tiny_config(down_dims=(16, 32), step_embed_dim=16, batch_size=8, warmup_steps=5,
                      checkpoint_every=6, log_every=1, use_ema=True)
    full = train(eps, cfg, steps=12, seed=3, run_dir=tmp_path / "full")
    first = train(eps, cfg, steps=12, seed=3, run_dir=tmp_path / "split", stop_after=6)
    assert first.step == 6 and len(first.losses) == 6
    second = train(eps, cfg, steps=12, seed=3, run_dir=tmp_path / "split", resume=True)
    assert second.step == 12 and len(second.losses) == 6
    assert np.abs(np.array(full.losses) - np.array(first.losses + second.losses)).max() < 1e-6
    a, b = read_checkpoint(tmp_path / "full"), read_checkpoint(tmp_path / "split")
    for key in a["model"]:
        assert torch.allclose(a["model"][key], b["model"][key], atol=1e-6), key
    for key in a["ema"]:
        assert torch.allclose(a["ema"][key], b["ema"][key], atol=1e-6), key
    lines = [json.loads(x) for x in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == list(range(1, 13))
    assert not list((tmp_path / "split" / "checkpoints").glob("*.tmp"))  # atomic writes leave nothing
    with pytest.raises(InputError):  # a different seed is not a resume of this run
        train(eps, cfg, steps=12, seed=4, run_dir=tmp_path / "split", resume=True)
    with pytest.raises(InputError):  # a fresh run never overwrites an existing one
        train(eps, cfg, steps=12, seed=3, run_dir=tmp_path / "split")


def test_predict_action_is_seeded_and_checks_shapes():
    ep = _synthetic_episode(np.random.default_rng(0))
    cfg = tiny_config(down_dims=(16, 32), step_embed_dim=16, n_keypoints=4)
    policy = KeypointDiffusionPolicy(cfg)
    a = policy.predict_action(ep.keypoints, ep.states[0], 0.0, seed=5)
    b = policy.predict_action(ep.keypoints, ep.states[0], 0.0, seed=5)
    c = policy.predict_action(ep.keypoints, ep.states[0], 0.0, seed=6)
    assert a.shape == (20, 10) and a.dtype == np.float32
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    with pytest.raises(InputError):
        policy.predict_action(ep.keypoints[:3], ep.states[0], 0.0)
    with pytest.raises(InputError):
        PolicyConfig(obs_source="magic")


def test_sampler_batches_the_modulations_of_all_steps_exactly():
    """predict_action_batch computes the FiLM modulations of all denoising steps in one
    batch; its chunks equal the plain loop over net(x, k, cond) for each observation."""
    cfg = tiny_config(down_dims=(16, 32), step_embed_dim=16, n_keypoints=4)
    torch.manual_seed(0)
    policy = KeypointDiffusionPolicy(cfg).eval()
    rng = np.random.default_rng(1)
    kp = torch.from_numpy(rng.normal(size=(3, 4, 3)).astype(np.float32))
    state = torch.from_numpy(rng.normal(size=(3, 10)).astype(np.float32))
    progress = torch.tensor([0.0, 0.4, 0.9])
    got = policy.predict_action_batch(kp, state, progress, generator=torch.Generator().manual_seed(3))
    sched = policy.infer_scheduler
    with torch.no_grad():
        cond = policy.encode_obs(kp, state, progress)
        x = torch.randn((3, cfg.horizon, 10), generator=torch.Generator().manual_seed(3))
        for k in sched.timesteps:
            x = sched.step(policy.net(x, k.expand(3), cond), k, x).prev_sample
        want = policy.action_normalizer.unnormalize(x)
    assert (want[0] - want[1]).abs().max() > 1e-2  # the three observations give different chunks
    # equal up to float32 rounding: the batched modulations sum in another order, and 20
    # denoising steps carry it on (1.0e-5 on 2 threads, 1.6e-5 on 1, on chunks of magnitude 1)
    assert torch.allclose(got, want, atol=1e-4)


# ---------------------------------------------------------------------- end to end
def test_tiny_train_and_rollout_in_the_simulator(tmp_path):
    from kdil_studio.policy.rollout import Outcome, oracle_keypoints, rollout
    from kdil_studio.sim.experts import run_expert_episode
    from kdil_studio.sim.world import SimEnv

    demos = [run_expert_episode("drawer", seed=s, render=False) for s in range(3)]
    eps = [oracle_episode(d) for d in demos]
    assert eps[0].keypoints.shape == (len(demos[0].keypoint_names), 3)
    # the zarr dataset path gives the same policy episodes as the in-memory one
    from kdil_studio.data.dataset import EpisodeDataset
    from kdil_studio.policy.dataset import episodes_from_dataset

    ds = EpisodeDataset.create(tmp_path / "demos.zarr", demos[0].cameras)
    for d in demos:
        ds.append(d)
    stored = episodes_from_dataset(EpisodeDataset.open(tmp_path / "demos.zarr"), "oracle")
    for a, b in zip(eps, stored):
        assert np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.actions, b.actions)
    with pytest.raises(InputError):
        episodes_from_dataset(EpisodeDataset.open(tmp_path / "demos.zarr"), "fine")
    cfg = tiny_config(obs_source="oracle", batch_size=16, checkpoint_every=10**6)
    train(eps, cfg, steps=60, seed=0, run_dir=tmp_path / "run", keypoint_names=demos[0].keypoint_names)
    policy, info = load_policy(tmp_path / "run")
    assert info["keypoint_names"] == demos[0].keypoint_names
    env = SimEnv("drawer", seed=100)
    try:
        result = rollout(env, policy, oracle_keypoints, info["mean_length"], seed=0, record=True)
        assert result.keypoints.shape == (len(demos[0].keypoint_names), 3)
        print(f"tiny end-to-end rollout: {result.outcome=} {result.steps=} {result.reason=}")
        # a 60-step tiny model is not expected to succeed; the run must reach a result
        limit = int(np.ceil(1.5 * info["mean_length"]))
        assert result.steps > 0 and result.replans == -(-result.steps // cfg.n_action_steps)
        assert result.observations == 1  # open loop: the first frame only
        if result.outcome is Outcome.SUCCESS:
            assert result.reason == "success" and env.success() is True
        elif result.outcome is Outcome.TIME_LIMIT:
            assert result.reason == "time_limit" and result.steps == limit
        else:
            assert result.outcome is Outcome.FAILURE and result.reason == env.failure()
        assert result.steps <= limit
        assert result.actions.shape == (result.steps, 10)
        assert np.all(np.isfinite(result.actions))
    finally:
        env.close()


def test_checkpoints_of_the_old_normalizer_are_refused(tmp_path):
    torch.save({"format": CHECKPOINT_FORMAT, "version": 1}, tmp_path / "old.pt")
    with pytest.raises(FormatError, match="retrain"):
        read_checkpoint(tmp_path / "old.pt")
