"""Feature extractors: protocol, registry, dinov2 (tiny random model, offline), kdil-dense, similarity."""

from __future__ import annotations

import hashlib
import io
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from kdil_studio.bench.features_speed import format_table
from kdil_studio.errors import FormatError, InputError, NotFoundError
from kdil_studio.features import dense
from kdil_studio.features.base import IMAGENET_MEAN, IMAGENET_STD, FeatureExtractor, FeatureMap
from kdil_studio.features.dense import (
    DenseConfig,
    DenseNet,
    Normalize,
    FusedInputConv,
    fused_for_inference,
    load_weights,
    save_weights,
)
from kdil_studio.features.registry import available, get_extractor
from kdil_studio.features.similarity import colormap, similarity
from kdil_studio.geometry.cloud import SemanticCloud, sample_feature_map

H, W = 100, 130


def image(batch: int | None = None, seed: int = 0) -> np.ndarray:
    shape = (H, W, 3) if batch is None else (batch, H, W, 3)
    return np.random.default_rng(seed).integers(0, 256, size=shape, dtype=np.uint8)


def norms(features: np.ndarray) -> np.ndarray:
    return np.linalg.norm(features, axis=-1)


# --------------------------------------------------------------------------- registry


def test_registry_names_and_unknown_name() -> None:
    assert available() == ["dinov2", "kdil-dense"]
    with pytest.raises(InputError, match="unknown feature backend 'dino'; known: dinov2, kdil-dense") as info:
        get_extractor("dino")
    assert "\n" not in str(info.value)


# --------------------------------------------------------------------------- dinov2


@pytest.fixture(scope="module")
def tiny_dinov2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2-layer, D = 32 random Dinov2Model saved like a downloaded one."""
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    config = Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, mlp_ratio=2,
                          image_size=28, patch_size=14)
    model_dir = tmp_path_factory.mktemp("dinov2-tiny")
    Dinov2Model(config).save_pretrained(model_dir)
    return model_dir


def test_dinov2_loads_offline_and_extracts_unit_patch_features(
    tiny_dinov2: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    extractor = get_extractor("dinov2", weights=tiny_dinov2)
    assert isinstance(extractor, FeatureExtractor)
    weights_file = tiny_dinov2 / "model.safetensors"
    expected_hash = hashlib.sha256(b"model.safetensors" + weights_file.read_bytes()).hexdigest()
    assert extractor.backend().name == "dinov2" and extractor.backend().dim == 32
    assert extractor.weights_hash == "sha256:" + expected_hash and extractor.stride == 14

    fmap = extractor.extract(image())
    # 130 x 100 -> resized to 126 x 98 -> 9 x 7 patches of 14.
    assert fmap.features.shape == (7, 9, 32) and fmap.features.dtype == np.float32
    assert fmap.stride == (130 / 9, 100 / 7) and fmap.image_size == (130, 100)
    assert np.abs(norms(fmap.features) - 1).max() < 1e-5

    # Same numbers as the model run by hand: ImageNet norm, CLS dropped, row-major patches.
    x = torch.from_numpy(image()).permute(2, 0, 1)[None].float() / 255
    x = F.interpolate(x, size=(98, 126), mode="bilinear", align_corners=False, antialias=True)
    x = (x - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        tokens = extractor.model(pixel_values=x).last_hidden_state[0, 1:]
    manual = F.normalize(tokens, dim=-1).reshape(7, 9, 32).numpy()
    assert np.abs(fmap.features - manual).max() < 1e-5

    batch = extractor.extract(np.stack([image(), image(seed=1)]))
    assert batch.features.shape == (2, 7, 9, 32) and batch.batched
    assert np.abs(batch.features[0] - fmap.features).max() < 1e-5


def test_dinov2_missing_weights_say_where_and_how(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    missing = tmp_path / "no-such-model"
    with pytest.raises(NotFoundError) as info:
        get_extractor("dinov2", weights=missing)
    message = str(info.value)
    assert str(missing) in message and "huggingface-cli download facebook/dinov2-small" in message
    assert "\n" not in message

    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    with pytest.raises(NotFoundError) as info:
        get_extractor("dinov2")
    assert str(tmp_path / "hub" / "models--facebook--dinov2-small") in str(info.value)
    assert "\n" not in str(info.value)


# --------------------------------------------------------------------------- kdil-dense


def test_dense_net_size_stride_and_unit_features() -> None:
    torch.manual_seed(0)
    net = DenseNet(DenseConfig()).eval()
    assert sum(p.numel() for p in net.parameters()) <= 5_000_000
    assert 16 <= net.config.dim <= 64
    with torch.no_grad():
        out = net(torch.rand(2, 3, 64, 96))
    assert out.shape == (2, net.config.dim, 16, 24)  # output stride 4
    assert torch.allclose(out.norm(dim=1), torch.ones(2, 16, 24), atol=1e-5)
    with pytest.raises(InputError, match="multiples of 32"):
        net(torch.rand(1, 3, 60, 96))
    with pytest.raises(InputError, match=r"\[16, 64\]"):
        DenseConfig(dim=8)


def test_fused_network_matches_batchnorm_network() -> None:
    torch.manual_seed(1)
    net = DenseNet(DenseConfig())
    with torch.no_grad():
        net.train()(torch.rand(4, 3, 64, 64) * 2)  # nontrivial running statistics
    fused = fused_for_inference(net)
    with torch.no_grad():
        # two sizes and a batch: the folded input normalisation keeps one border offset per size
        for x in (torch.rand(1, 3, 64, 96), torch.rand(2, 3, 96, 64), torch.rand(1, 3, 64, 96)):
            assert (net.eval()(x) - fused(x)).abs().max() < 1e-5
    assert len(fused.normalize._offsets) == 2
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())


def test_fused_input_conv_is_exact_at_the_padded_border() -> None:
    """The folded normalisation and the normals' half-resolution convolution give the first
    convolution of the normalised, upsampled input everywhere, its first and last rows and
    columns included."""
    torch.manual_seed(3)
    normalize = Normalize((0.4, 0.5, 0.6), (0.2, 0.25, 0.3))
    rgb_conv = torch.nn.Conv2d(3, 5, 3, stride=2, padding=1)
    x = torch.rand(2, 3, 33, 20)
    with torch.no_grad():
        folded = FusedInputConv(rgb_conv, normalize)
        assert (folded(x) - rgb_conv(normalize(x))).abs().max() < 1e-5
        # the offset is not one constant: the border differs from the inside
        offset = folded._offset(33, 20)
        assert (offset[0, :, 0, 0] - offset[0, :, 5, 5]).abs().max() > 1e-3
        conv = torch.nn.Conv2d(6, 5, 3, stride=2, padding=1)
        x, normals = torch.rand(2, 3, 34, 20), torch.rand(2, 3, 17, 10) * 2 - 1
        expected = conv(normalize(x, normals))
        got = FusedInputConv(conv, normalize)(x, normals)
        assert got.shape == expected.shape == (2, 5, 17, 10)
        assert (got - expected).abs().max() < 1e-5
        assert (got - FusedInputConv(conv, normalize)(x, torch.zeros_like(normals))).abs().max() > 0.1
    with pytest.raises(InputError, match="zero-padded"):
        FusedInputConv(torch.nn.Conv2d(3, 5, 3, stride=2, padding=1, padding_mode="reflect"), normalize)
    with pytest.raises(InputError, match="stride 2"):
        FusedInputConv(torch.nn.Conv2d(3, 5, 5, stride=2, padding=2), normalize)


def test_dense_weights_round_trip_and_hash_check(tmp_path: Path) -> None:
    torch.manual_seed(2)
    net = DenseNet(DenseConfig(dim=16))
    path = tmp_path / "kdil-dense.pt"
    digest = save_weights(net, path, training={"loss": "pixelwise-contrastive", "steps": 0})
    assert digest == "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()
    assert (tmp_path / "kdil-dense.pt.sha256").read_text().split() == [digest[7:], "kdil-dense.pt"]

    loaded, training, loaded_digest = load_weights(path)
    assert training == {"loss": "pixelwise-contrastive", "steps": 0} and loaded_digest == digest
    x = torch.rand(1, 3, 32, 64)
    with torch.no_grad():
        assert torch.equal(loaded(x), net.eval()(x))

    extractor = get_extractor("kdil-dense", weights=path)
    assert extractor.backend().dim == 16 and extractor.weights_hash == digest
    fmap = extractor.extract(image())
    # 130 x 100 -> resized to 128 x 96 -> 32 x 24 cells.
    assert fmap.features.shape == (24, 32, 16) and fmap.stride == (130 / 32, 100 / 24)
    assert np.abs(norms(fmap.features) - 1).max() < 1e-5

    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(FormatError, match="does not match its hash"):
        load_weights(path)
    (tmp_path / "kdil-dense.pt.sha256").unlink()
    with pytest.raises(NotFoundError, match="hash file"):
        load_weights(path)


def test_dense_without_built_weights_says_how_to_build(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dense, "SHIPPED_WEIGHTS", tmp_path / "kdil-dense.pt")
    with pytest.raises(NotFoundError) as info:
        get_extractor("kdil-dense")
    message = str(info.value)
    assert "not built yet" in message and str(tmp_path / "kdil-dense.pt") in message
    assert "kdil-studio features train --out kdil_studio/features/weights/kdil-dense.pt" in message


def test_extractor_input_and_device_errors() -> None:
    extractor = dense.DenseExtractor(DenseNet(DenseConfig()), "sha256:test")
    with pytest.raises(InputError, match="uint8"):
        extractor.extract(image().astype(np.float32))
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="CUDA is not available"):
            dense.DenseExtractor(DenseNet(DenseConfig()), "sha256:test", device="cuda")


def test_feature_map_sample_matches_sample_feature_map() -> None:
    features = np.random.default_rng(3).normal(size=(2, 6, 8, 4)).astype(np.float32)
    fmap = FeatureMap(features=features, stride=(8.0, 8.0), image_size=(64, 48))
    pixels = np.array([[0, 0], [10, 20], [63, 47]])
    np.testing.assert_array_equal(fmap.sample(pixels, index=1), sample_feature_map(features[1], pixels, (64, 48)))
    with pytest.raises(InputError, match="index"):
        fmap.sample(pixels)


# --------------------------------------------------------------------------- similarity


def test_similarity_is_one_minus_half_unit_distance() -> None:
    theta = np.linspace(0, np.pi, 9)
    g = np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], axis=1).astype(np.float32) * 3.0
    s = similarity(np.array([2.0, 0.0, 0.0]), g)
    assert s.dtype == np.float32 and s.shape == (9,)
    # Unit vectors at angle theta are 2 sin(theta / 2) apart.
    np.testing.assert_allclose(s, 1 - np.sin(theta / 2), atol=1e-6)
    assert s[0] == 1.0 and abs(s[4] - (1 - np.sqrt(0.5))) < 1e-6 and s[-1] < 1e-6
    assert np.all(np.diff(s) < 0)  # monotone in distance

    rng = np.random.default_rng(4)
    features = rng.normal(size=(5000, 32)).astype(np.float32)
    features[7] = 0
    cloud = SemanticCloud(points=np.zeros((5000, 3), np.float32), colors=np.zeros((5000, 3), np.uint8),
                          features=features, pixels=np.zeros((5000, 2), np.int32),
                          camera_index=np.zeros(5000, np.int16))
    s = similarity(features[11] * 0.3, cloud)
    assert s.min() >= 0 and s.max() <= 1 and s[11] > 1 - 1e-6 and s[7] == 0.5
    with pytest.raises(InputError, match="nonzero"):
        similarity(np.zeros(32), features)


def test_colormap_endpoints_and_clipping() -> None:
    turbo = colormap(np.array([0.0, 1.0, -3.0, 7.0]))
    assert turbo.dtype == np.uint8 and turbo.shape == (4, 3)
    assert turbo.tolist() == [[48, 18, 59], [122, 4, 3], [48, 18, 59], [122, 4, 3]]
    assert colormap(np.array([0.0, 1.0]), "viridis").tolist() == [[68, 1, 84], [253, 231, 37]]
    assert colormap(np.zeros(0)).shape == (0, 3)
    with pytest.raises(InputError, match="known: turbo, viridis"):
        colormap(np.zeros(3), "jet")


def test_bench_table_reports_both_backends() -> None:
    result = {"threads": 2, "repeats": 5,
              "kdil-dense": {"input": [640, 480], "ms_per_frame": 31.25, "network_ms": 28.5, "goal_ms": 40.0,
                             "with_normals_ms": 41.5, "normals_ms": 6.0, "params": 733388, "dim": 32, "stride": 4},
              "dinov2-vits14": {"input": [448, 448], "ms_per_frame": 812.0, "params": 21629184, "dim": 384,
                                "stride": 14}}
    table = format_table(result)
    assert "640x480      31.2" in table and "448x448     812.0" in table
    assert "+depth      41.5   (normals alone 6.0 ms)" in table and "goal <= 40 ms: met, with normals NOT met" in table


def test_normals_weights_take_rgb_and_normals_and_say_so(tmp_path: Path) -> None:
    """A kdil-dense checkpoint with ``normals`` takes six input channels and needs the view's
    normals; the normals change the features; RGB-only weights refuse normals."""
    torch.manual_seed(4)
    net = DenseNet(DenseConfig(dim=16, normals=True))
    with torch.no_grad():
        net.train()(torch.rand(2, 3, 64, 64), torch.rand(2, 3, 32, 32) * 2 - 1)  # nontrivial running statistics
    path = tmp_path / "normals.pt"
    save_weights(net, path, training={})
    extractor = get_extractor("kdil-dense", weights=path)
    assert extractor.uses_normals
    up = np.zeros((H // 2, W // 2, 3), np.float32)
    up[..., 2] = -1.0
    tilted = np.zeros_like(up)
    tilted[..., 1:] = (-0.6, -0.8)
    a, b = extractor.extract(image(), normals=up), extractor.extract(image(), normals=tilted)
    assert a.features.shape == (24, 32, 16) and np.abs(norms(a.features) - 1).max() < 1e-5
    assert np.abs(a.features - b.features).max() > 0.05
    # the same as the unfused network on the resized input, the normals resized to half of it
    varied = np.random.default_rng(5).uniform(-1, 1, up.shape).astype(np.float32)
    rgb = F.interpolate(torch.from_numpy(image()).permute(2, 0, 1)[None].float() / 255, size=(96, 128),
                        mode="bilinear", align_corners=False, antialias=True)
    half = F.interpolate(torch.from_numpy(varied).permute(2, 0, 1)[None], size=(48, 64), mode="bilinear",
                         align_corners=False)
    with torch.no_grad():
        expected = net.eval()(rgb, half)[0].permute(1, 2, 0).numpy()
    assert np.abs(extractor.extract(image(), normals=varied).features - expected).max() < 1e-4
    with pytest.raises(InputError, match=r"normals \(1, 3, 48, 64\)"):
        net(rgb, half[..., :32])
    batch = extractor.extract(np.stack([image(), image(seed=1)]), normals=np.stack([up, tilted]))
    assert np.abs(batch.features[1] - extractor.extract(image(seed=1), normals=tilted).features).max() < 1e-5
    with pytest.raises(InputError, match="take surface normals"):
        extractor.extract(image())
    with pytest.raises(InputError, match="per view for 2"):
        extractor.extract(np.stack([image(), image()]), normals=up)
    rgb_only = dense.DenseExtractor(DenseNet(DenseConfig()), "sha256:test")
    assert not rgb_only.uses_normals
    with pytest.raises(InputError, match="RGB only"):
        rgb_only.extract(image(), normals=up)


def test_checkpoints_from_before_normals_load_as_rgb_only(tmp_path: Path) -> None:
    """A checkpoint whose config has no ``normals`` field (written before it existed) loads as
    RGB-only; the shipped weights take normals."""
    net = DenseNet(DenseConfig(dim=16))
    config = {k: v for k, v in asdict(net.config).items() if k != "normals"}
    buffer = io.BytesIO()
    torch.save({"format": dense.FORMAT, "config": config, "training": {}, "state_dict": net.state_dict()}, buffer)
    path = tmp_path / "old.pt"
    path.write_bytes(buffer.getvalue())
    (tmp_path / "old.pt.sha256").write_text(hashlib.sha256(buffer.getvalue()).hexdigest() + "  old.pt\n")
    loaded, _, _ = load_weights(path)
    assert loaded.config.normals is False and loaded.config.in_channels == 3
    assert load_weights(dense.SHIPPED_WEIGHTS)[0].config.normals


def test_bench_times_its_cases_in_turn(monkeypatch: pytest.MonkeyPatch) -> None:
    """One call of every case per round (after the warm-up), so a slow spell hits them alike;
    each case's median is over its own calls."""
    from kdil_studio.bench import features_speed

    calls: list[str] = []
    clock = iter(range(10_000))  # every perf_counter read is one second later
    monkeypatch.setattr(features_speed.time, "perf_counter", lambda: float(next(clock)))

    def case(name: str, seconds: int):
        def fn() -> None:
            calls.append(name)
            for _ in range(seconds - 1):  # the stop read adds the last second
                next(clock)
        return fn

    medians = features_speed._interleaved_medians_ms({"a": case("a", 1), "b": case("b", 3)}, repeats=4)
    warm = features_speed.WARMUP
    assert calls[:2 * warm] == ["a"] * warm + ["b"] * warm
    assert calls[2 * warm:] == ["a", "b"] * 4
    assert medians == {"a": 1000.0, "b": 3000.0}
