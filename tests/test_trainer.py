"""The trainer: frozen and fine-tune modes, checkpoints, exact resume, refusal to mix runs."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lmls.config_io import flat_config
from lmls.data.config import AugmentConfig, GoalMode
from lmls.errors import ConfigError, DatasetError
from lmls.models.checkpoint import load_checkpoint
from lmls.models.config import EncoderConfig
from lmls.training import trainer as trainer_module
from lmls.training.config import LMLSConfig, SamplerConfig, TrainMode
from lmls.training.trainer import train

from conftest import assert_same_weights, make_episode, write_dataset


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("train") / "ds"
    return write_dataset(root, [make_episode(14, seed=k, size=(32, 32)) for k in range(5)])


def config(dataset: Path, out: Path, **overrides: object) -> LMLSConfig:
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
        "sampler": SamplerConfig(negatives=16),
        "goal": GoalMode.LATER,
        "val_fraction": 0.2,
        "encoder": EncoderConfig(embedding_dim=16),
    }
    base.update(overrides)
    return flat_config(LMLSConfig, **base)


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


def test_view_negatives_train_and_the_validation_loss_is_measured_without_them(
    small_dataset: Path, tmp_path: Path
) -> None:
    train(config(small_dataset, tmp_path / "plain", epochs=2))
    train(config(small_dataset, tmp_path / "views", epochs=2, sampler=SamplerConfig(negatives=16, view_negatives=3)))
    read = lambda run: [json.loads(x) for x in (tmp_path / run / "metrics.jsonl").read_text().splitlines()]  # noqa: E731
    plain, views = read("plain"), read("views")
    assert all(-1 <= m["train/view_cos"] <= 1 for m in views) and "train/view_cos" not in plain[0]
    assert "val/view_cos" not in views[0]  # the validation batch has no view negatives
    assert plain[0]["val/loss_distance"] != views[0]["val/loss_distance"]  # the same batch, other weights
    _, _, saved = load_checkpoint(tmp_path / "views")
    assert saved["config"]["sampler"]["view_negatives"] == 3


def test_a_gripper_delay_reaches_the_labels_g_trains_on(
    small_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from lmls.training import run as run_module

    seen = []
    real = run_module.labelled_frames

    def recording(*args, **kwargs):
        frames, labels = real(*args, **kwargs)
        seen.append(int(labels.sum()))
        return frames, labels

    monkeypatch.setattr(run_module, "labelled_frames", recording)
    train(config(small_dataset, tmp_path / "late", epochs=1, gripper_delay=2))
    late, seen[:] = list(seen), []
    from lmls.data.dataset import EpisodeDataset
    from lmls.data.transitions import split_episodes

    train_episodes, val_episodes = split_episodes(5, 0.2, 0)
    ds = EpisodeDataset(small_dataset)
    plain = [int(real(ds, e, None, 0)[1].sum()) for e in (train_episodes, train_episodes, val_episodes)]
    assert len(late) == 3 and all(b < a for a, b in zip(plain, late, strict=True))  # G's, the constant's, val's
    _, _, saved = load_checkpoint(tmp_path / "late")
    assert saved["config"]["run"]["gripper_delay"] == 2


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
    from lmls.data.trunk_features import TrunkFeatures
    from lmls.models.encoder import Trunk

    ds = EpisodeDataset(small_dataset, frame_cache=True, cache_dir=tmp_path / "cache", progress=False)
    trunk = Trunk().train()
    before = trunk.resnet.bn1.running_mean.clone()
    features = TrunkFeatures(ds, trunk, AugmentConfig(input_size=32), False, 1, 0, torch.device("cpu"), progress=False)
    mean, std = features.statistics(np.arange(20), seed=0)
    assert torch.equal(trunk.resnet.bn1.running_mean, before) and trunk.training
    assert mean.shape == std.shape == (512,) and float(std.max()) > 0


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
    from lmls.training.config import SamplerConfig

    train(config(small_dataset, tmp_path / "run", epochs=1))
    path = tmp_path / "run" / "checkpoints" / "last" / "config.json"
    saved = json.loads(path.read_text())
    del saved["config"]["sampler"]["shared_negatives"], saved["config"]["loss"]["chunk"]
    path.write_text(json.dumps(saved))
    shared = config(small_dataset, tmp_path / "run", epochs=2)
    shared.sampler = SamplerConfig(negatives=shared.sampler.negatives, shared_negatives=True)
    with pytest.raises(ConfigError, match="different shared_negatives"):
        train(shared)
    train(config(small_dataset, tmp_path / "run", epochs=2))
    assert json.loads(path.read_text())["epoch"] == 2


def test_a_run_saved_in_the_flat_layout_of_earlier_versions_resumes(small_dataset: Path, tmp_path: Path) -> None:
    """Runs saved before the shared RunConfig kept every setting at the top level (LMLS's goal and validation
    share under sampler): `migrate_config` maps them, so such a run resumes, and other settings are still refused."""
    train(config(small_dataset, tmp_path / "straight", epochs=2))
    train(config(small_dataset, tmp_path / "old", epochs=1))
    path = tmp_path / "old" / "checkpoints" / "last" / "config.json"
    saved = json.loads(path.read_text())
    nested = saved["config"]
    flat = {**nested.pop("run"), **nested.pop("optim"), **nested}
    flat["sampler"] |= {"goal": flat.pop("goal"), "val_fraction": flat.pop("val_fraction")}
    saved["config"] = flat
    del saved["method"]  # LMLS checkpoints did not name their method
    path.write_text(json.dumps(saved))
    with pytest.raises(ConfigError, match=r"different val_fraction \(saved 0.2, now 0.3\)"):
        train(config(small_dataset, tmp_path / "old", epochs=2, val_fraction=0.3))
    train(config(small_dataset, tmp_path / "old", epochs=2))
    assert_same_weights(tmp_path / "straight", tmp_path / "old")


def test_last_links_to_the_newest_epoch_and_every_file_has_one_mode(small_dataset: Path, tmp_path: Path) -> None:
    """As LeRobot keeps them: every epoch is saved as epoch-NNNN, checkpoints/last is a relative symlink to the
    newest, and older epochs are pruned to the newest keep_checkpoints multiples of save_every."""
    run = tmp_path / "run"
    train(config(small_dataset, run, epochs=7, save_every=2, keep_checkpoints=2))
    folder = run / "checkpoints"
    assert (folder / "last").is_symlink() and os.readlink(folder / "last") == "epoch-0007"
    assert sorted(p.name for p in folder.glob("epoch-*")) == ["epoch-0004", "epoch-0006", "epoch-0007"]
    modes = {f.stat().st_mode & 0o777 for f in (folder / "epoch-0007").iterdir()}
    modes |= {f.stat().st_mode & 0o777 for f in (folder / "best").iterdir()}
    assert len(modes) == 1, modes  # model.safetensors too (safetensors writes it owner-only)
    assert load_checkpoint(run)[2]["epoch"] == 7


def test_a_copied_last_folder_of_earlier_versions_becomes_its_epoch(small_dataset: Path, tmp_path: Path) -> None:
    """Earlier versions rewrote checkpoints/last as a full folder: resuming keeps it as epoch-NNNN and links to
    the new newest epoch; the result equals an uninterrupted run's."""
    train(config(small_dataset, tmp_path / "straight", epochs=3))
    old = tmp_path / "old" / "checkpoints"
    train(config(small_dataset, tmp_path / "old", epochs=2, save_every=2))
    target = old / os.readlink(old / "last")
    (old / "last").unlink()
    os.replace(target, old / "last")  # the layout of earlier versions: last is the folder itself
    train(config(small_dataset, tmp_path / "old", epochs=3, save_every=2))
    assert os.readlink(old / "last") == "epoch-0003" and (old / "epoch-0002" / "config.json").is_file()
    assert_same_weights(tmp_path / "straight", tmp_path / "old")


def test_without_symlinks_last_is_a_file_naming_the_epoch(
    small_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_symlinks(*args: object, **kwargs: object) -> None:
        raise OSError("symbolic links are not supported here")

    monkeypatch.setattr(os, "symlink", no_symlinks)
    train(config(small_dataset, tmp_path / "run", epochs=2))
    last = tmp_path / "run" / "checkpoints" / "last"
    assert last.is_file() and last.read_text().strip() == "epoch-0002"
    assert load_checkpoint(tmp_path / "run")[2]["epoch"] == 2 and load_checkpoint(last)[2]["epoch"] == 2
    train(config(small_dataset, tmp_path / "run", epochs=3))  # resumes through the pointer file
    assert last.read_text().strip() == "epoch-0003"
