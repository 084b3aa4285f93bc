"""One training run, whatever the method: data, trunk, resume, metrics and checkpoints.

Every method (LMLS, BC, IBC, IQL) trains the same way around its own step:

    run = TrainingRun(config)              # opens the dataset, splits it, draws candidates and G's frames
    model = ...(run.make_trunk(), ...)     # the method's model
    features = run.features(model.trunk)   # trunk features: cached (frozen) or computed (fine-tune)
    state = run.resume(model, optimizer)   # the method's own saved state, or None for a fresh run
    for epoch in run.epochs():
        ...                                # the method's step, over the epoch's batches
        run.end_epoch(epoch, metrics, samples, model, optimizer, state)
    return run.result()

`end_epoch` appends metrics.jsonl and TensorBoard, writes checkpoints/last
(and epoch and best checkpoints), so a rerun of the same command resumes
exactly; a run folder is resumed only with the settings it was made with
(`lmls.training.checkpoint.check_resumable`).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lmls import geometry
from lmls.atomic import write_text
from lmls.config_io import config_record, config_to_dict
from lmls.data.dataset import EpisodeDataset
from lmls.data.transitions import TransitionIndex, constant_label, labelled_frames, split_episodes
from lmls.data.trunk_features import TrunkFeatures
from lmls.errors import ConfigError
from lmls.models.checkpoint import last_checkpoint, load_weights
from lmls.models.encoder import Trunk, make_trunk
from lmls.models.weights import load_trunk_state_dict
from lmls.training import distributed
from lmls.training.checkpoint import check_resumable, save_checkpoint, save_epoch
from lmls.training.config import RunConfig, TrainMode

__all__ = ["TrainResult", "TrainingRun", "check_batch", "describe_model"]

log = logging.getLogger(__name__)

# Settings that change how a run reports or how fast it goes, never what it computes: a resumed run may change them
# (epochs may grow: a longer run continues a shorter one).
OPERATIONAL = (
    "run.out",
    "run.device",
    "run.cache_dir",
    "run.frame_cache",
    "run.progress",
    "run.save_every",
    "run.keep_checkpoints",
    "run.keep_best",
    "optim.epochs",
    "steps",
    "processes",
    "dist_timeout",
    "precision",
    "channels_last",
    "compile",
    "loader_workers",
)


@dataclass
class TrainResult:
    """What a training run produced."""

    run_dir: Path
    """The run folder."""
    checkpoint: Path
    """Its checkpoints/last."""
    epochs: int
    """Epochs trained in all (gradient steps for IQL)."""
    metrics: dict[str, float]
    """The last epoch's metrics (train/..., val/...)."""
    seconds: float
    """Training time of this invocation (a resumed run: only what it added)."""
    samples_per_second: float
    """Training transitions per second in this invocation."""


def gripper_constant(ds: EpisodeDataset, train_episodes: Sequence[int], seed: int, delay: int) -> int | None:
    """The gripper state every labelled frame of the training episodes has (1 closed), or None where they carry
    both: what a run records as `gripper_constant` (`lmls.control.gripper_rule`). Read from all of them, as G's
    `gripper_frames` may be a subset that misses the rarer state."""
    return constant_label(labelled_frames(ds, train_episodes, None, seed, delay)[1])


def describe_model(run: RunConfig, ds: EpisodeDataset, train_index: TransitionIndex) -> dict[str, object]:
    """What the checkpoint's model expects and what a controller needs to execute its actions."""
    steps = np.concatenate([ds.step_sizes(int(e)) for e in np.unique(train_index.episode)])
    return {
        "embedding_dim": run.encoder.embedding_dim,
        "action_dim": geometry.action_dim(run.encoding),
        "standardize_features": run.encoder.standardize_features,
        "pool_grid": run.encoder.pool_grid,
        "encoding": run.encoding.value,
        "input_size": run.augment.input_size,
        "resize_size": run.augment.resize_size,
        "stride": run.stride,
        "image_shape": list(ds.image_shape),
        "fps": ds.fps,
        "median_step_m": float(np.median(steps)),
        "source": ds.reader.lmls_section().get("source", {}),
    }


class TrainingRun:
    """The run around a method's step: its data, folder, resume, metrics and checkpoints."""

    def __init__(
        self,
        config: Any,
        world: distributed.World | None = None,
        best_metric: str = "val/loss",
        epochs: int | None = None,
        check: Callable[[EpisodeDataset], None] | None = None,
    ) -> None:
        """`config` is a method's config (it nests a RunConfig as `run`); `best_metric` is the validation metric
        checkpoints/best minimises; `epochs` the run's length (default: config.optim.epochs); `check` refuses a
        dataset the method cannot train on. Every check (the run folder, the trunk's weights file, the dataset,
        `check`) runs before any frame is decoded, so bad input is refused at once and leaves no cache behind."""
        self.config, self.method = config, config.method
        self.settings: RunConfig = config.run
        self.world = world or distributed.World(device=distributed.resolve_device(self.settings.device))
        self.device = self.world.device
        self.dir = self.settings.folder(self.method)
        self.best_metric = best_metric
        self.total_epochs = int(epochs if epochs is not None else config.optim.epochs)
        self.frozen = self.settings.mode is TrainMode.FROZEN
        # refuse a folder holding another run before any dataset is opened or cache built
        self.saved_state = check_resumable(self.dir, self.method, config_to_dict(config), self._defaults(), OPERATIONAL)
        run = self.settings
        self._trunk_state = load_trunk_state_dict(run.encoder.weights, run.encoder.weights_path)
        torch.manual_seed(run.seed)
        self.ds = EpisodeDataset(run.dataset, stride=run.stride)
        if check is not None:
            check(self.ds)
        self.train_episodes, self.val_episodes = split_episodes(self.ds.num_episodes, run.val_fraction, run.seed)
        self.train_index = TransitionIndex(self.ds, self.train_episodes, run.encoding)
        self.val_index = TransitionIndex(self.ds, self.val_episodes, run.encoding) if len(self.val_episodes) else None
        if run.frame_cache:
            with distributed.main_first(self.world):  # rank 0 builds the frame cache, the others then read it
                self.ds.use_frame_cache(run.cache_dir, run.progress and self.world.main)
        rng = np.random.default_rng([run.seed, 47])
        rows = rng.choice(len(self.train_index), run.candidates, replace=len(self.train_index) < run.candidates)
        self.candidates = torch.from_numpy(self.train_index.actions[rows])
        """(N, |a|) training actions stored with the model: the planner's candidates."""
        delay = run.gripper_delay
        self.gripper_frames, self.gripper_labels = labelled_frames(
            self.ds, self.train_episodes, run.gripper_frames, run.seed, delay
        )
        self.gripper_constant = gripper_constant(self.ds, self.train_episodes, run.seed, delay)
        """The gripper state every labelled training frame has (1 closed), or None; controllers then hold it."""
        if self.gripper_constant is not None:
            state = "closed" if self.gripper_constant else "open"
            log.info("every labelled training frame has the gripper %s: the controllers hold it %s", state, state)
        self.val_gripper = (
            labelled_frames(self.ds, self.val_episodes, 512, run.seed, delay)
            if len(self.val_episodes)
            else (np.zeros(0, np.int64), np.zeros(0, np.int64))
        )
        self.model_info = describe_model(run, self.ds, self.train_index)
        self.start_epoch, self.metrics = 0, {}
        self.best = {"epoch": 0, best_metric: float("inf")}
        self.seconds, self.samples = 0.0, 0
        self.record = {**config_record("train", config), "method": self.method, "world_size": self.world.size}
        self._writer = None
        self._bar = None

    def _defaults(self) -> dict:
        """The method config's defaults as a dict, for settings that older runs did not save."""
        run = RunConfig(dataset=self.settings.dataset)
        return config_to_dict(type(self.config)(run=run))

    # --- setup -------------------------------------------------------------------------------------------------

    def make_trunk(self) -> Trunk:
        """The ResNet-18 trunk with the configured initial weights (random init draws from the run's seed)."""
        encoder = self.settings.encoder
        state, self._trunk_state = self._trunk_state, None  # read when the run was checked; not kept past here
        return make_trunk(encoder.weights, encoder.weights_path, encoder.pool_grid, state=state)

    def features(self, trunk: Trunk, views: int | None = None) -> TrunkFeatures:
        """Trunk features of dataset frames: the shared feature cache (frozen) or the trunk itself (fine-tune).
        `views`: augmented views to cache per frame (default the run's; 0 for a method that reads centre views
        only, whose cache then costs one trunk pass per frame)."""
        run = self.settings
        with distributed.main_first(self.world):  # rank 0 builds the feature cache
            return TrunkFeatures(
                self.ds,
                trunk,
                run.augment,
                self.frozen,
                run.views if views is None else views,
                run.seed,
                self.device,
                run.cache_dir,
                run.progress and self.world.main,
                run.feature_encoder,
            )

    def resume(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer | None) -> dict | None:
        """Loads checkpoints/last into `model` and `optimizer` when the folder holds this run; returns the saved
        training state (the method's own entries included) or None for a fresh run. A method whose optimizer
        lives in its own state (IQL's, inside d3rlpy) passes None and restores it from the returned state."""
        state = self.saved_state
        if state is not None:
            last = last_checkpoint(self.dir)
            self.candidates = load_weights(last, model)
            if optimizer is not None:
                optimizer.load_state_dict(state["optimizer"])
            self.start_epoch = int(state["epoch"])
            saved = json.loads((last / "config.json").read_text())
            self.metrics, self.best = saved.get("metrics", {}), saved.get("best", self.best)
            self.seconds = 0.0
            log.info("resuming %s from epoch %d", self.dir, self.start_epoch)
        distributed.check(self.world, self.start_epoch, "the epoch to resume from")
        self.write_record()
        self._trim_metrics()
        return state

    def _trim_metrics(self) -> None:
        """Keeps the lines of metrics.jsonl up to the epoch the run goes on from: a run killed after logging an
        epoch but before checkpointing it trains that epoch again, and one killed mid-line left half a line."""
        path = self.dir / "metrics.jsonl"
        if not self.world.main or not path.is_file():
            return
        kept = []
        for line in path.read_text().splitlines():
            try:
                epoch = json.loads(line).get("epoch")
            except json.JSONDecodeError:
                continue
            if isinstance(epoch, int) and epoch <= self.start_epoch:
                kept.append(line + "\n")
        write_text(path, "".join(kept))

    def write_record(self) -> None:
        """Writes the run's config.json (command, version, argv, the resolved config) into the run folder."""
        if self.world.main:
            self.dir.mkdir(parents=True, exist_ok=True)
            write_text(self.dir / "config.json", json.dumps(self.record, indent=2) + "\n")

    # --- the loop ------------------------------------------------------------------------------------------------

    def epochs(self) -> Iterator[int]:
        """The epochs still to train (0-based), with a progress bar and TensorBoard on the main process."""
        from tqdm import tqdm

        if self.world.main:
            from torch.utils.tensorboard import SummaryWriter

            # a resumed run drops the events an interrupted invocation logged past its checkpoint
            self._writer = SummaryWriter(str(self.dir / "tensorboard"), purge_step=self.start_epoch + 1)
        self._bar = tqdm(
            range(self.start_epoch, self.total_epochs),
            desc=f"train {self.method}",
            unit="epoch",
            disable=not (self.settings.progress and self.world.main),
            initial=self.start_epoch,
            total=self.total_epochs,
        )
        try:
            for epoch in self._bar:
                self._epoch_started = time.perf_counter()
                yield epoch
        finally:
            if self._writer is not None:
                self._writer.close()

    def end_epoch(
        self,
        epoch: int,
        metrics: dict[str, float],
        samples: int,
        model: torch.nn.Module,
        optimizer: torch.optim.Optimizer | None,
        state: dict[str, Any] | None = None,
        run_metrics: dict[str, float] | None = None,
    ) -> None:
        """Records epoch `epoch` (0-based): its `metrics` (train/... and val/...), the `samples` it trained on; writes
        checkpoints/last with `state` (the method's own resumable state) beside the optimizer's. `run_metrics` are
        the run's and not the epoch's (IQL's reward statistics, G fitted once): the checkpoint records them,
        metrics.jsonl does not repeat them on every line."""
        epoch_seconds = time.perf_counter() - self._epoch_started
        self.seconds += epoch_seconds
        self.samples += samples
        if not self.world.main:
            return  # rank 0 logs and writes checkpoints
        metrics = {**metrics, "train/epoch_seconds": epoch_seconds, "epoch": epoch + 1}
        self.metrics = metrics
        improved = metrics.get(self.best_metric, float("inf")) < self.best[self.best_metric]
        if improved:
            self.best = {"epoch": epoch + 1, self.best_metric: metrics[self.best_metric]}
        for key, value in metrics.items():
            if key != "epoch" and self._writer is not None:
                self._writer.add_scalar(key, value, epoch + 1)
        with (self.dir / "metrics.jsonl").open("a") as handle:
            handle.write(json.dumps(metrics) + "\n")
        if self._bar is not None:
            shown = {k.split("/", 1)[1]: f"{v:.3f}" for k, v in metrics.items() if k in ("train/loss", "val/loss")}
            self._bar.set_postfix(**shown)
        checkpoint_config = {
            **self.record,
            "model": self.model_info,
            "epoch": epoch + 1,
            "gripper_trained": bool(len(self.gripper_frames)),
            "gripper_constant": self.gripper_constant,
            "metrics": {**metrics, **(run_metrics or {})},
            "best": self.best,
            "dataset_frames": self.ds.num_frames,
            "samples_seen": int(self.samples),
        }
        optimizer_state = {} if optimizer is None else {"optimizer": optimizer.state_dict()}
        training_state = {**optimizer_state, "epoch": epoch + 1, **(state or {})}
        run = self.settings
        folder = self.dir / "checkpoints"
        save_epoch(
            folder,
            epoch + 1,
            model,
            self.candidates,
            checkpoint_config,
            training_state,
            run.save_every,
            run.keep_checkpoints,
        )
        if improved and run.keep_best:
            save_checkpoint(folder / "best", model, self.candidates, checkpoint_config)

    def result(self) -> TrainResult:
        return TrainResult(
            self.dir,
            self.dir / "checkpoints" / "last",
            self.total_epochs,
            self.metrics,
            self.seconds,
            self.samples / max(self.seconds, 1e-9),
        )


def check_batch(world: distributed.World, batch_size: int) -> None:
    if world.distributed and batch_size < world.size:
        raise ConfigError(f"batch_size {batch_size} is smaller than the {world.size} processes; raise it")
