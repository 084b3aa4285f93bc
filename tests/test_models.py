"""Models: weight loaders on checkpoints written in each layout, encoder and dynamics maths."""

from __future__ import annotations

import logging
import pickle
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from torchvision.models import resnet18

from lmls.errors import ConfigError, LmlsError
from lmls.models import encoder as encoder_module
from lmls.models.config import ENCODER_PATHS, EncoderConfig, TrunkWeights
from lmls.models.dynamics import Dynamics
from lmls.models.encoder import Encoder, ProjectionHead, Trunk, available_path, encoder_path, make_trunk
from lmls.models.gripper import GripperClassifier

IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


@pytest.fixture(scope="module")
def reference() -> torch.nn.Module:
    torch.manual_seed(0)
    net = resnet18(weights=None)
    net.eval()
    return net


@pytest.fixture(scope="module")
def images() -> torch.Tensor:
    return torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(1))


def reference_features(net: torch.nn.Module, images: torch.Tensor) -> torch.Tensor:
    """What R3M computes: 0-255 input, / 255, ImageNet normalisation, ResNet-18 without fc."""
    x255 = images * 255.0
    x = (x255 / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    trunk = torch.nn.Sequential(*list(net.children())[:-1])
    return trunk(x).flatten(1)


def test_r3m_model_pt_loads_and_matches_r3m_preprocessing(tmp_path: Path, reference, images) -> None:
    state = {f"module.convnet.{k}": v for k, v in reference.state_dict().items() if not k.startswith("fc.")}
    state["module.lang_rew.pred.0.weight"] = torch.zeros(4, 4)  # R3M's language head rides along
    path = tmp_path / "model.pt"
    torch.save({"r3m": state}, path)
    trunk = make_trunk(TrunkWeights.R3M, path).eval()
    with torch.no_grad():
        torch.testing.assert_close(trunk(images), reference_features(reference, images))


def test_torchvision_state_dict_loads(tmp_path: Path, reference, images) -> None:
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)  # includes the ImageNet fc, which is dropped
    trunk = make_trunk("torchvision", path).eval()
    with torch.no_grad():
        torch.testing.assert_close(trunk(images), reference_features(reference, images))
    wrapped = tmp_path / "wrapped.pth"
    torch.save({"state_dict": reference.state_dict()}, wrapped)
    make_trunk("torchvision", wrapped)


def test_lmls_safetensors_trunk_loads(tmp_path: Path, reference, images) -> None:
    path = tmp_path / "model.safetensors"
    save_file(
        {f"trunk.{k}": v.contiguous() for k, v in reference.state_dict().items() if not k.startswith("fc.")}, path
    )
    trunk = make_trunk("lmls", path).eval()
    with torch.no_grad():
        torch.testing.assert_close(trunk(images), reference_features(reference, images))


def test_random_init_is_stated_loudly(caplog: pytest.LogCaptureFixture) -> None:
    make_trunk("random")
    assert "RANDOMLY INITIALISED" in caplog.text


def test_weight_files_that_are_wrong_are_refused(tmp_path: Path, reference) -> None:
    with pytest.raises(LmlsError, match="missing"):
        make_trunk("r3m", tmp_path / "nothing.pt")
    not_r3m = tmp_path / "plain.pt"
    torch.save(reference.state_dict(), not_r3m)
    with pytest.raises(LmlsError, match="expected the key 'r3m'"):
        make_trunk("r3m", not_r3m)
    resnet34_like = tmp_path / "wrong.pth"
    state = dict(reference.state_dict())
    state["layer1.0.conv1.weight"] = torch.zeros(3, 3, 3, 3)
    torch.save(state, resnet34_like)
    with pytest.raises(LmlsError, match="layer1.0.conv1.weight has shape"):
        make_trunk("torchvision", resnet34_like)
    code = tmp_path / "code.pt"
    code.write_bytes(pickle.dumps(Path("x"), protocol=2))  # an object, not tensors: weights_only refuses it
    with pytest.raises(LmlsError, match="weights-only"):
        make_trunk("torchvision", code)
    with pytest.raises(ConfigError, match="--weights-path"):
        EncoderConfig(weights="r3m")
    with pytest.raises(LmlsError, match="available: random, r3m, torchvision, lmls"):
        EncoderConfig(weights="clip")


def test_encoder_outputs_unit_embeddings(images) -> None:
    encoder = Encoder.from_config(EncoderConfig(embedding_dim=16)).eval()
    with torch.no_grad():
        z = encoder(images)
    assert z.shape == (2, 16)
    torch.testing.assert_close(z.norm(dim=-1), torch.ones(2))


def test_head_standardises_with_dataset_statistics() -> None:
    head = ProjectionHead(embedding_dim=8, in_dim=4)
    features = torch.randn(5, 4) * 100 + 50
    head.set_feature_stats(features.mean(0), features.std(0))
    plain = ProjectionHead(embedding_dim=8, in_dim=4, standardize=False)
    plain.linear.load_state_dict(head.linear.state_dict())
    standardized = (features - features.mean(0)) / features.std(0)
    torch.testing.assert_close(head(features), plain(standardized))


def test_candidate_scoring_equals_pairwise_forward() -> None:
    torch.manual_seed(0)
    dynamics = Dynamics(embedding_dim=16, action_dim=3, hidden_dim=32)
    dynamics.set_action_stats(torch.tensor([0.0, 0.01, 0.0]), torch.tensor([0.005, 0.005, 0.01]))
    z = torch.nn.functional.normalize(torch.randn(4, 16), dim=-1)
    candidates = torch.randn(7, 3) * 0.01
    batched = dynamics.forward_candidates(z, dynamics.action_features(candidates))
    assert batched.shape == (4, 7, 16)
    for b in range(4):
        pairwise = dynamics(z[b].expand(7, 16), candidates)
        torch.testing.assert_close(batched[b], pairwise)
    torch.testing.assert_close(batched.norm(dim=-1), torch.ones(4, 7))


def test_gripper_classifier_gives_one_logit_per_image() -> None:
    assert GripperClassifier()(torch.randn(6, 512)).shape == (6,)


def test_pool_grid_keeps_where_things_are(images) -> None:
    trunk = Trunk(pool_grid=2).eval()
    assert trunk.feature_dim == 2048
    with torch.no_grad():
        features = trunk(images)
        flipped = trunk(images.flip(-1))
        pooled = Trunk().eval()
        pooled.load_state_dict(trunk.state_dict())
        global_features = pooled(images)
    assert features.shape == (2, 2048)
    # the 2x2 cells average to the global pool, channel-major
    torch.testing.assert_close(features.view(2, 512, 4).mean(-1), global_features, rtol=1e-5, atol=1e-5)
    # a mirrored image moves features between the left and right cells
    cells, mirrored = features.view(2, 512, 2, 2), flipped.view(2, 512, 2, 2)
    assert not torch.allclose(cells, mirrored, atol=1e-3)
    with pytest.raises(ConfigError, match="pool_grid"):
        EncoderConfig(pool_grid=0)


def test_standardisation_floors_dead_features() -> None:
    from lmls.models.baselines import GoalInputs
    from lmls.models.encoder import std_floor

    std = torch.tensor([1.0, 2.0, 3.0, 0.0])  # the last feature never varied in the statistics' frames
    floored = std_floor(std)
    assert floored[:3].tolist() == [1.0, 2.0, 3.0] and floored[3] == pytest.approx(0.015)
    head = ProjectionHead(4, 4)
    head.set_feature_stats(torch.zeros(4), std)
    goal_inputs = GoalInputs(4)
    goal_inputs.set_feature_stats(torch.zeros(4), std)
    spike = torch.tensor([[0.0, 0.0, 0.0, 1.0]])  # an augmented view where the dead feature fires
    assert goal_inputs.standardize(spike).abs().max() < 100  # not 10^6
    assert torch.equal(head.feature_std, goal_inputs.feature_std)


_COMPILED = pytest.mark.slow  # inductor compiles a ResNet-18 for minutes with an empty cache on two cores


@pytest.mark.parametrize(
    "path", [pytest.param(p, marks=_COMPILED) if p in ("compile", "int8") else p for p in ENCODER_PATHS if p != "eager"]
)
def test_every_encoder_path_computes_the_eager_trunks_features(path: str, images, monkeypatch) -> None:
    """Each inference path of the trunk against the eager fp32 reference, on two images and a batch of one:
    the fp32 paths to float rounding, bf16 and int8 to their precision (cosine per image; int8 calibrated on
    other images of the same kind). bf16 runs as on a CPU with bf16 instructions, whatever this one has."""
    monkeypatch.setattr(encoder_module, "cpu_flags", lambda: {"avx512_bf16"})
    torch.manual_seed(0)
    trunk = Trunk(pool_grid=2).eval()
    with torch.no_grad():
        for layer in trunk.modules():  # batch norm statistics away from identity, as trained weights have
            if isinstance(layer, torch.nn.BatchNorm2d):
                layer.running_mean.uniform_(-0.2, 0.2)
                layer.running_var.uniform_(0.5, 2.0)
        reference = trunk(images)
        calibration = torch.rand(16, 3, 64, 64, generator=torch.Generator().manual_seed(2))
        fast = encoder_path(trunk, 64, torch.device("cpu"), path, calibration)
        out, single = fast(images), fast(images[:1])
    assert out.dtype == torch.float32 and out.shape == reference.shape
    low_precision = path in ("bf16", "int8")
    if low_precision:
        cosine = torch.nn.functional.cosine_similarity(out, reference, dim=1)
        assert float(cosine.min()) > 0.99 and not torch.equal(out, reference)
    else:
        torch.testing.assert_close(out, reference, atol=1e-4, rtol=1e-4)
    tolerance = 5e-2 if low_precision else 1e-4
    torch.testing.assert_close(single, out[:1], atol=tolerance, rtol=tolerance)
    assert trunk.training is False and next(trunk.parameters()).is_contiguous()  # the given trunk is left as it was


def test_bf16_on_a_cpu_without_bf16_instructions_runs_fp32_and_says_so_once(monkeypatch, caplog) -> None:
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    monkeypatch.setattr(encoder_module, "_FELL_BACK", set())
    monkeypatch.setattr(encoder_module, "cpu_flags", lambda: {"avx2", "fma", "avx512_vnni"})
    with caplog.at_level(logging.WARNING, logger="lmls.models.encoder"):
        assert available_path("bf16", cpu) == "channels-last" == available_path("bf16", cpu)
        fast = encoder_path(Trunk(), 32, cpu, "bf16")
    assert sum("no native bf16 instructions" in r.getMessage() for r in caplog.records) == 1
    assert not fast.bf16  # the fp32 channels-last module
    assert available_path("int8", cpu) == "int8" and available_path("bf16", cuda) == "bf16"
    monkeypatch.setattr(encoder_module, "cpu_flags", lambda: {"avx2", "amx_bf16"})
    assert available_path("bf16", cpu) == "bf16"


def test_the_int8_trunk_needs_its_calibration_images() -> None:
    with pytest.raises(ValueError, match="needs calibration images"):
        encoder_path(Trunk(), 32, torch.device("cpu"), "int8")


def test_an_unknown_encoder_path_lists_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="valid: traced, eager, channels-last, compile, bf16, int8"):
        encoder_path(Trunk(), 32, torch.device("cpu"), "int4")
