"""The trainer: frozen and fine-tune modes, checkpoints, exact resume, refusal to mix runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lmls.errors import ConfigError, DatasetError
from lmls.models.encoder import EncoderConfig
from lmls.training import trainer as trainer_module
from lmls.training.augment import AugmentConfig
from lmls.training.checkpoint import load_checkpoint
from lmls.training.sampler import GoalMode, SamplerConfig
from lmls.training.trainer import TrainConfig, TrainMode, train

from conftest import make_episode, write_dataset


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("train") / "ds"
    return write_dataset(root, [make_episode(14, seed=k, size=(32, 32)) for k in range(5)])


def config(dataset: Path, out: Path, **overrides: object) -> TrainConfig:
    base = {
        "dataset": dataset,
        "out": out,
        "epochs": 4,
        "batch_size": 8,
        "views": 2,
        "candidates": 32,
        "progress": False,
        "cache_dir": out.parent / "cache",
        "augment": AugmentConfig(input_size=32),
        "sampler": SamplerConfig(negatives=16, goal=GoalMode.LATER, val_fraction=0.2),
        "encoder": EncoderConfig(embedding_dim=16),
    }
    base.update(overrides)
    return TrainConfig(**base)


def test_frozen_training_writes_a_loadable_checkpoint(small_dataset: Path, tmp_path: Path) -> None:
    result = train(config(small_dataset, tmp_path / "run", epochs=30, lr=3e-3))
    lines = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [m["epoch"] for m in lines] == list(range(1, 31))
    assert lines[-1]["train/loss_distance"] < lines[0]["train/loss_distance"]  # it learns
    assert {"val/top1", "val/loss_dynamics", "train/gripper_accuracy"} <= set(lines[-1])
    model, candidates, saved = load_checkpoint(tmp_path / "run")
    assert candidates.shape == (32, 3)
    assert saved["model"]["action_dim"] == 3 and saved["model"]["input_size"] == 32 and saved["epoch"] == 30
    assert saved["gripper_trained"] is True
    assert (tmp_path / "run" / "config.json").is_file() and list((tmp_path / "run" / "tensorboard").iterdir())
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == ["best", "epoch-0030", "last"]
    with torch.no_grad():
        z, _ = model.embed(torch.rand(2, 3, 32, 32))
    torch.testing.assert_close(z.norm(dim=-1), torch.ones(2))
    assert result.samples_per_second > 0


def weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(run / "checkpoints" / "last" / "model.safetensors")


def assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for key in wa:
        torch.testing.assert_close(wa[key], wb[key], rtol=0, atol=0, msg=key)


def test_resume_gives_the_same_result_as_an_uninterrupted_run(small_dataset: Path, tmp_path: Path) -> None:
    train(config(small_dataset, tmp_path / "straight", epochs=4))
    train(config(small_dataset, tmp_path / "resumed", epochs=2))
    train(config(small_dataset, tmp_path / "resumed", epochs=4))
    assert_same_weights(tmp_path / "straight", tmp_path / "resumed")


def test_a_killed_run_resumes_to_the_same_result(
    small_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    train(config(small_dataset, tmp_path / "straight", epochs=3))
    real = trainer_module._batch_loss
    calls = {"n": 0}

    def dying(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 9:  # in the middle of the second epoch
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(trainer_module, "_batch_loss", dying)
    with pytest.raises(KeyboardInterrupt):
        train(config(small_dataset, tmp_path / "killed", epochs=3))
    monkeypatch.setattr(trainer_module, "_batch_loss", real)
    assert json.loads((tmp_path / "killed/checkpoints/last/config.json").read_text())["epoch"] == 1
    train(config(small_dataset, tmp_path / "killed", epochs=3))
    assert_same_weights(tmp_path / "straight", tmp_path / "killed")


def test_a_run_folder_with_other_settings_is_refused(small_dataset: Path, tmp_path: Path) -> None:
    train(config(small_dataset, tmp_path / "run", epochs=1))
    before = weights(tmp_path / "run")
    with pytest.raises(ConfigError, match="different lr"):
        train(config(small_dataset, tmp_path / "run", epochs=2, lr=5e-4))
    after = weights(tmp_path / "run")
    for key in before:
        torch.testing.assert_close(before[key], after[key], rtol=0, atol=0)


def test_finetune_mode_trains_every_weight(small_dataset: Path, tmp_path: Path) -> None:
    train(config(small_dataset, tmp_path / "frozen", epochs=1))
    train(config(small_dataset, tmp_path / "fine", epochs=1, mode=TrainMode.FINETUNE))
    frozen, fine = weights(tmp_path / "frozen"), weights(tmp_path / "fine")
    key = "encoder.trunk.resnet.conv1.weight"
    initial = weights(tmp_path / "frozen")[key]
    assert not torch.equal(fine[key], initial)
    assert torch.equal(frozen[key], initial)


def test_gripper_subset_and_matrix_encoding(small_dataset: Path, tmp_path: Path) -> None:
    train(config(small_dataset, tmp_path / "run", epochs=1, gripper_frames=10, encoding="matrix"))
    _, candidates, saved = load_checkpoint(tmp_path / "run")
    assert candidates.shape == (32, 12) and saved["model"]["action_dim"] == 12


def test_datasets_too_short_to_train_on_are_refused(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ds", [make_episode(3, seed=0, size=(32, 32))])
    with pytest.raises(DatasetError, match="no episode has two frames"):
        train(config(root, tmp_path / "run", stride=5))
    assert not (tmp_path / "run").exists()


def test_feature_statistics_leave_batch_norm_untouched(small_dataset: Path, tmp_path: Path) -> None:
    import numpy as np

    from lmls.data.dataset import EpisodeDataset
    from lmls.models.encoder import Trunk
    from lmls.models.lmls_model import LMLSModel
    from lmls.training.sampler import TransitionIndex

    cfg = config(small_dataset, tmp_path / "run", mode=TrainMode.FINETUNE)
    ds = EpisodeDataset(small_dataset, frame_cache=True, cache_dir=tmp_path / "cache", progress=False)
    model = LMLSModel(Trunk(), 16, 3)
    before = model.trunk.resnet.bn1.running_mean.clone()
    embedder = trainer_module._Embedder(cfg, ds, model, torch.device("cpu"))
    trainer_module._set_statistics(model, embedder, TransitionIndex(ds, np.arange(3), "translation"), seed=0)
    assert torch.equal(model.trunk.resnet.bn1.running_mean, before) and model.trunk.training
    assert not torch.equal(model.head.feature_std, torch.ones(512))


def test_pool_grid_trains_and_reloads(small_dataset: Path, tmp_path: Path) -> None:
    train(config(small_dataset, tmp_path / "run", epochs=2, encoder=EncoderConfig(embedding_dim=16, pool_grid=2)))
    model, _, saved = load_checkpoint(tmp_path / "run")
    assert saved["model"]["pool_grid"] == 2 and model.trunk.feature_dim == 2048
    assert model.head.linear.in_features == 2048 and model.gripper.linear.in_features == 2048


def test_best_checkpoint_is_the_lowest_validation_loss(small_dataset: Path, tmp_path: Path) -> None:
    train(config(small_dataset, tmp_path / "run", epochs=6, lr=3e-3))
    lines = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    best_line = min(lines, key=lambda m: m["val/loss_distance"])
    _, _, saved = load_checkpoint(tmp_path / "run" / "checkpoints" / "best")
    assert saved["epoch"] == best_line["epoch"]
    assert saved["best"] == {"epoch": best_line["epoch"], "val/loss_distance": best_line["val/loss_distance"]}


def test_a_run_from_before_an_option_existed_still_resumes(small_dataset: Path, tmp_path: Path) -> None:
    """A run saved before sampler.shared_negatives and loss.chunk existed resumes at their defaults only."""
    from lmls.training.sampler import SamplerConfig

    train(config(small_dataset, tmp_path / "run", epochs=1))
    path = tmp_path / "run" / "checkpoints" / "last" / "config.json"
    saved = json.loads(path.read_text())
    del saved["config"]["sampler"]["shared_negatives"], saved["config"]["loss"]["chunk"]
    path.write_text(json.dumps(saved))
    shared = config(small_dataset, tmp_path / "run", epochs=2)
    shared.sampler = SamplerConfig(negatives=shared.sampler.negatives, shared_negatives=True)
    with pytest.raises(ConfigError, match="different sampler"):
        train(shared)
    train(config(small_dataset, tmp_path / "run", epochs=2))
    assert json.loads(path.read_text())["epoch"] == 2
