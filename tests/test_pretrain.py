"""lmls pretrain: the time-contrastive loss, and a trunk that lmls train accepts."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from lmls.config_io import flat_config
from lmls.data.config import AugmentConfig
from lmls.errors import DatasetError
from lmls.models.config import EncoderConfig, TrunkWeights
from lmls.models.encoder import make_trunk
from lmls.training.config import LMLSConfig, PretrainConfig, SamplerConfig
from lmls.training.pretrain import pretrain, time_contrastive_loss
from lmls.training.trainer import train

from conftest import make_episode, write_dataset


def test_loss_prefers_close_positives_and_counts_batch_negatives() -> None:
    anchor = torch.tensor([[0.0, 0.0], [10.0, 0.0]])
    good = time_contrastive_loss(anchor, anchor + 0.1, anchor + 5.0, 0.0, 0.0)
    bad = time_contrastive_loss(anchor, anchor + 5.0, anchor + 0.1, 0.0, 0.0)
    assert good[1]["accuracy"] == 1.0 and bad[1]["accuracy"] == 0.0
    assert good[0] < bad[0]
    # By hand for anchor 0: logits [-|0.1,0.1|, -|5,5|, -|10.1,0.1|] (its positive, its negative, the other positive).
    logits = -torch.tensor([[0.02**0.5 * 1.0, 50**0.5, (10.1**2 + 0.01) ** 0.5]])
    by_hand = torch.nn.functional.cross_entropy(logits, torch.zeros(1, dtype=torch.long))
    logits_1 = -torch.tensor([[0.02**0.5, 50**0.5, (9.9**2 + 0.01) ** 0.5]])
    by_hand = (by_hand + torch.nn.functional.cross_entropy(logits_1, torch.zeros(1, dtype=torch.long))) / 2
    torch.testing.assert_close(good[0], by_hand)


def test_pretrain_writes_a_trunk_that_train_accepts(tmp_path: Path) -> None:
    data = write_dataset(
        tmp_path / "other-task", [make_episode(16, seed=k, size=(32, 32), task="door") for k in range(3)]
    )
    result = pretrain(
        PretrainConfig(
            datasets=[data],
            out=tmp_path / "pre",
            steps=3,
            batch_size=4,
            window=2,
            progress=False,
            cache_dir=tmp_path / "cache",
            augment=AugmentConfig(input_size=32),
        )
    )
    assert result.path.is_file()
    record = json.loads((tmp_path / "pre" / "config.json").read_text())
    assert record["tasks"] == ["door"] and record["command"] == "pretrain"
    trunk = make_trunk(TrunkWeights.LMLS, result.path)
    assert trunk.eval()(torch.rand(2, 3, 32, 32)).shape == (2, 512)
    target = write_dataset(tmp_path / "push", [make_episode(10, seed=9 + k, size=(32, 32)) for k in range(2)])
    train(
        flat_config(
            LMLSConfig,
            dataset=target,
            out=tmp_path / "run",
            epochs=1,
            batch_size=8,
            views=1,
            candidates=8,
            progress=False,
            cache_dir=tmp_path / "cache",
            augment=AugmentConfig(input_size=32),
            sampler=SamplerConfig(negatives=4),
            encoder=EncoderConfig(weights=TrunkWeights.LMLS, weights_path=result.path),
        )
    )
    assert (tmp_path / "run" / "checkpoints" / "last" / "model.safetensors").is_file()


def test_pretrain_needs_long_enough_episodes(tmp_path: Path) -> None:
    data = write_dataset(tmp_path / "d", [make_episode(6, seed=0, size=(32, 32))])
    with pytest.raises(DatasetError, match="longer than"):
        pretrain(
            PretrainConfig(
                datasets=[data],
                out=tmp_path / "pre",
                steps=1,
                window=3,
                progress=False,
                cache_dir=tmp_path / "cache",
                augment=AugmentConfig(input_size=32),
            )
        )
