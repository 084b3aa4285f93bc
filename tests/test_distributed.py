"""Data-parallel training: two gloo processes on CPU match one process, resume across world sizes, fail loudly."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from lmls.config_io import flat_config
from lmls.data.config import AugmentConfig
from lmls.errors import ConfigError
from lmls.models.config import EncoderConfig
from lmls.training import distributed
from lmls.training.config import LMLSConfig, SamplerConfig
from lmls.training.trainer import train

from conftest import make_episode, write_dataset

ARGS = [
    "--preset",
    "paper",
    "--mode",
    "frozen",
    "--epochs",
    "2",
    "--batch-size",
    "8",
    "--views",
    "2",
    "--candidates",
    "16",
    "--input-size",
    "32",
]
ARGS += ["--negatives", "8", "--embedding-dim", "16", "--no-progress", "--save-every", "1"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ddp")
    return write_dataset(root / "ds", [make_episode(14 + 2 * k, seed=k) for k in range(5)])


def _config(dataset: Path, out: Path, **kwargs: object) -> LMLSConfig:
    defaults = dict(
        epochs=2,
        batch_size=8,
        views=2,
        candidates=16,
        save_every=1,
        progress=False,
        augment=AugmentConfig(input_size=32),
        sampler=SamplerConfig(negatives=8),
        encoder=EncoderConfig(embedding_dim=16),
    )
    return flat_config(LMLSConfig, dataset=dataset, out=out, **(defaults | kwargs))


def _weights(run: Path, checkpoint: str = "last") -> dict[str, torch.Tensor]:
    return load_file(run / "checkpoints" / checkpoint / "model.safetensors")


def _assert_same_weights(a: Path, b: Path, atol: float = 2e-5) -> None:
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys()
    for key in wa:
        torch.testing.assert_close(wa[key], wb[key], atol=atol, rtol=1e-4, msg=key)


def test_torchrun_two_processes_match_one(dataset: Path, tmp_path: Path) -> None:
    single = tmp_path / "single"
    train(_config(dataset, single, cache_dir=tmp_path / "cache1"))
    ddp = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1", LMLS_CACHE_DIR=str(tmp_path / "cache2"))
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    command += ["-m", "lmls", "train", str(dataset), "--out", str(ddp), *ARGS]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    _assert_same_weights(single, ddp)
    one = [json.loads(line) for line in (single / "metrics.jsonl").read_text().splitlines()]
    two = [json.loads(line) for line in (ddp / "metrics.jsonl").read_text().splitlines()]
    assert len(two) == 2  # rank 0 alone wrote the log
    for a, b in zip(one, two, strict=True):
        assert b["train/loss"] == pytest.approx(a["train/loss"], rel=1e-4)
        assert b["val/loss"] == pytest.approx(a["val/loss"], rel=1e-4)
    saved = json.loads((ddp / "checkpoints" / "last" / "config.json").read_text())
    assert saved["world_size"] == 2


def test_resume_with_another_number_of_processes(dataset: Path, tmp_path: Path) -> None:
    reference = tmp_path / "reference"
    train(_config(dataset, reference, epochs=3, cache_dir=tmp_path / "cache"))
    run = tmp_path / "run"
    result = train(_config(dataset, run, epochs=1, processes=2, cache_dir=tmp_path / "cache"))  # lmls spawns two
    assert result.epochs == 1 and json.loads((run / "config.json").read_text())["world_size"] == 2
    train(_config(dataset, run, epochs=3, cache_dir=tmp_path / "cache"))  # resumed by one process
    _assert_same_weights(reference, run)


def test_bad_distributed_settings_fail_clearly(dataset: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="processes must be >= 1"):
        _config(dataset, tmp_path / "x", processes=0)
    with pytest.raises(distributed.DistributedError, match="a training process failed: .*batch_size 1 is smaller"):
        train(_config(dataset, tmp_path / "small", batch_size=1, processes=2, cache_dir=tmp_path / "cache"))


def _dying_peer(rank: int, port: int, out: str) -> None:
    import datetime

    import torch.distributed as dist

    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    dist.init_process_group("gloo", rank=rank, world_size=2, timeout=datetime.timedelta(seconds=5))
    world = distributed.World(torch.device("cpu"), rank, 2, rank)
    tensor = torch.ones(1)
    distributed.guarded(world, lambda: dist.all_reduce(tensor), "a first all-reduce")
    if rank == 1:
        os._exit(0)  # dies without a word, as a crashed or killed process does
    try:
        distributed.guarded(world, lambda: dist.all_reduce(tensor), "the gradient all-reduce")
    except distributed.DistributedError as err:
        Path(out).write_text(str(err))


def _disagreeing_peer(rank: int, port: int, out: str) -> None:
    import datetime

    import torch.distributed as dist

    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    dist.init_process_group("gloo", rank=rank, world_size=2, timeout=datetime.timedelta(seconds=20))
    world = distributed.World(torch.device("cpu"), rank, 2, rank)
    try:
        distributed.check(world, 3 + rank, "the epoch to resume from")  # e.g. started from different run folders
    except distributed.DistributedError as err:
        Path(f"{out}.{rank}").write_text(str(err))
    dist.destroy_process_group()


def test_processes_that_disagree_on_the_resume_epoch_are_refused(tmp_path: Path) -> None:
    import torch.multiprocessing as mp

    out = tmp_path / "error"
    mp.start_processes(_disagreeing_peer, args=(distributed._free_port(), str(out)), nprocs=2, start_method="spawn")
    for rank in (0, 1):
        assert "disagree on the epoch to resume from: [3, 4]" in Path(f"{out}.{rank}").read_text()


def test_a_dead_rank_makes_the_others_fail_instead_of_hanging(tmp_path: Path) -> None:
    import time

    import torch.multiprocessing as mp

    out = tmp_path / "error.txt"
    started = time.perf_counter()
    context = mp.start_processes(
        _dying_peer, args=(distributed._free_port(), str(out)), nprocs=2, start_method="spawn", join=False
    )
    for process in context.processes:
        process.join(timeout=60)
    assert time.perf_counter() - started < 60
    message = out.read_text()
    assert "rank 0 of 2: the gradient all-reduce failed" in message and "another process" in message


def test_share_splits_a_batch_into_near_equal_contiguous_parts() -> None:
    parts = [distributed.share(10, distributed.World(torch.device("cpu"), r, 3)) for r in range(3)]
    assert [len(p) for p in parts] == [4, 3, 3]
    np.testing.assert_array_equal(np.concatenate(parts), np.arange(10))


@pytest.mark.parametrize("views", [0, 2])
def test_weighted_shares_of_a_batch_add_up_to_its_loss(dataset: Path, tmp_path: Path, views: int) -> None:
    """What each process computes: its rows' loss, weighted by its share, sums to the global batch's loss (with
    view negatives too: each process embeds its own rows' negative frames)."""
    from lmls.data.dataset import EpisodeDataset
    from lmls.data.transitions import TransitionIndex, ViewNeighbours
    from lmls.data.trunk_features import TrunkFeatures
    from lmls.models.encoder import make_trunk
    from lmls.models.lmls_model import LMLSModel
    from lmls.training import trainer as trainer_module
    from lmls.training.sampler import TransitionSampler

    config = _config(
        dataset,
        tmp_path / "run",
        cache_dir=tmp_path / "cache",
        sampler=SamplerConfig(negatives=8, view_negatives=views),
    )
    ds = EpisodeDataset(dataset, frame_cache=True, cache_dir=tmp_path / "cache", progress=False)
    index = TransitionIndex(ds, np.arange(ds.num_episodes), "translation")
    model = LMLSModel(make_trunk("random", None, 1), 16, 3)
    features = TrunkFeatures(
        ds, model.trunk, config.run.augment, True, config.run.views, 0, torch.device("cpu"), tmp_path / "cache", False
    )
    embedder = trainer_module._Embedder(model, features, torch.device("cpu"))
    neighbours = ViewNeighbours(ds, np.arange(ds.num_episodes), 4) if views else None
    sampler = TransitionSampler(index, config.sampler, config.run.goal, 9, 0, neighbours)
    batch = sampler.next_batch()
    assert (batch.view_negatives is None) == (views == 0)
    full, _ = trainer_module._batch_loss(embedder, batch, sampler, config, torch.Generator().manual_seed(3), True)
    total = 0.0
    for rank in range(3):
        rows = distributed.share(len(batch.frames), distributed.World(torch.device("cpu"), rank, 3))
        part, _ = trainer_module._batch_loss(
            embedder, batch, sampler, config, torch.Generator().manual_seed(3), True, rows
        )
        total += part.item() * len(rows) / len(batch.frames)
    assert total == pytest.approx(full.item(), rel=1e-5)
    assert len(rows) == 3 and not np.array_equal(rows, np.arange(9))


@pytest.mark.parametrize("views", [0, pytest.param(2, marks=pytest.mark.slow)])
def test_streaming_decode_in_loader_workers_matches_the_frame_cache(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, views: int
) -> None:
    """Fine-tune mode without the decoded-frame cache: DataLoader workers decode each batch's frames (the view
    negatives' frames too)."""
    from lmls.data.frame_stream import FrameLoader
    from lmls.training import trainer as trainer_module
    from lmls.training.config import TrainMode

    served: list[int] = []

    class CountingLoader(FrameLoader):
        def batches(self, lists):
            for images in super().batches(lists):
                served.append(len(images))
                yield images

    monkeypatch.setattr(trainer_module, "FrameLoader", CountingLoader)

    common = dict(
        mode=TrainMode.FINETUNE, epochs=1, gripper_frames=20, sampler=SamplerConfig(negatives=8, view_negatives=views)
    )
    cached = tmp_path / "cached"
    train(_config(dataset, cached, cache_dir=tmp_path / "cache1", **common))
    assert list((tmp_path / "cache1").glob("frames/*/frames.npy"))  # the reference decoded every frame once
    streamed = tmp_path / "streamed"
    train(_config(dataset, streamed, frame_cache=False, loader_workers=2, cache_dir=tmp_path / "cache2", **common))
    assert not (tmp_path / "cache2" / "frames").exists()  # nothing decoded to disk: frames were streamed
    assert len(served) >= 2 and sum(served) >= 3 * 8  # the workers decoded every batch (and G's frames)
    _assert_same_weights(cached, streamed, atol=1e-6)
