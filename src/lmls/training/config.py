"""What a training run is made of, torch-free, so `lmls train --help` answers at once.

`RunConfig` is what every method's run shares: the data and its split, the
seed, the device and caches, the trunk and its augmentation, the stored
candidate actions, the gripper classifier G and the checkpoints. Each method's
config nests one `RunConfig` and adds its own model and optimisation settings;
`lmls.training.run.TrainingRun` carries any of them out. The defaults are the
paper's hyper-parameters with a frozen trunk; `lmls.training.presets` holds
named sets of overrides, e.g. `cpu`, the recipe the bench and `lmls demo` run.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, ClassVar

import tyro

from lmls import geometry
from lmls.data.config import AugmentConfig, GoalMode
from lmls.errors import ConfigError
from lmls.models.config import EncoderConfig, EncoderPath, TrunkWeights

__all__ = [
    "BCConfig",
    "IBCConfig",
    "IQLConfig",
    "LMLSConfig",
    "LossConfig",
    "NegativeMode",
    "OptimConfig",
    "Precision",
    "PretrainConfig",
    "RunConfig",
    "SamplerConfig",
    "TrainMode",
]


class TrainMode(str, enum.Enum):
    FROZEN = "frozen"
    """Fixed trunk, cached features; only the heads train (minutes on a CPU)."""
    FINETUNE = "finetune"
    """Every weight trains, images encoded every step (the paper; a GPU job)."""


class Precision(str, enum.Enum):
    FP32 = "fp32"
    """Float32 everywhere."""
    BF16 = "bf16"
    """Autocast to bfloat16 in forward passes (weights and optimiser state stay float32)."""


class NegativeMode(str, enum.Enum):
    DATASET = "dataset"
    """M actions drawn from the training actions per sample (the paper)."""
    POOL = "pool"
    """A fixed pool; the positive is the pool member nearest the true action (the authors' code)."""


def _at_least_one(config: object, *names: str) -> None:
    for name in names:
        if getattr(config, name) < 1:
            raise ConfigError(f"{name} must be >= 1, got {getattr(config, name)}")


@dataclass
class RunConfig:
    """What every method's training run shares."""

    # Data
    dataset: Annotated[Path, tyro.conf.Positional]
    """Dataset folder written by lmls collect or lmls import."""
    encoding: geometry.ActionEncoding = geometry.ActionEncoding.TRANSLATION
    """Action encoding: translation (3-d, push, pick-place, door), matrix (12-d, knob) or direction (unit vector,
    the authors' code)."""
    stride: int = 1
    """Use every stride-th frame (the authors' code: 5)."""
    goal: GoalMode = GoalMode.LAST
    """Goal image of a training tuple: the episode's last frame (paper), a random later frame (authors' code), or
    a random later frame with the gripper labelled closed (later-closed; the last frame where there is none)."""
    val_fraction: float = 0.1
    """Share of episodes held out for validation, split by episode and drawn from --seed: every method trained
    with the same seed holds out the same episodes."""
    seed: int = 0
    """Seed of the split, sampling, augmentation and initialisation."""
    # Trunk
    mode: TrainMode = TrainMode.FROZEN
    """frozen (trunk fixed, features cached once) or finetune (every weight trains; the paper, a GPU job)."""
    views: int = 4
    """Frozen mode: augmented views cached per frame (view 0, the centre crop, is extra)."""
    feature_encoder: EncoderPath = "traced"
    """Frozen mode: how the trunk computes the cached features (as the planner's --encoder: traced, eager,
    channels-last, compile, bf16 or int8, calibrated on 64 of the dataset's frames). traced and eager give
    the same features to about 1e-5 and share a cache; the others have caches of their own."""
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """Image encoder and its initial weights."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Input size and augmentations."""
    # Gripper and planner
    gripper_frames: int | None = None
    """Labelled frames G trains on: None for all, or a random subset of this many (paper: fewer than 100)."""
    gripper_delay: int = 0
    """Frames G's labels lag behind the demonstrator's command (stored frames, before the stride): each frame
    takes the label of the frame this many earlier, so G learns to close where the fingers had closed rather
    than where closing began, for demonstrators whose fingers take that long (paper: 0)."""
    gripper_weight: float = 1.0
    """Weight of G's binary cross-entropy beside the method's loss."""
    candidates: int = 4096
    """Training actions stored with the model: the planner's candidates (paper: 4096)."""
    # Where and how
    out: Path | None = None
    """Run folder: checkpoints/, metrics.jsonl, tensorboard/ (default: runs/<method>)."""
    device: str = "auto"
    """cuda, cpu, or auto (cuda when present)."""
    cache_dir: Path | None = None
    """Where frame and feature caches live (default: $LMLS_CACHE_DIR, else ~/.cache/lmls)."""
    frame_cache: bool = True
    """Decode every frame once into a memory-mapped cache on disk (fast random access); off: decode on demand."""
    progress: bool = True
    """Show progress bars."""
    # Checkpoints
    save_every: int = 50
    """Keep checkpoints/epoch-NNNN of every this many epochs; every epoch is saved and checkpoints/last links to the
    newest, while older epochs that are not a multiple of this are removed."""
    keep_checkpoints: int = 3
    """How many of the epoch-NNNN folders kept by save_every to keep (the most recent; the newest epoch stays)."""
    keep_best: bool = True
    """Also keep checkpoints/best: the epoch with the lowest validation loss (LMLS: its InfoNCE distance loss;
    needs validation episodes)."""

    def __post_init__(self) -> None:
        self.encoding = geometry.ActionEncoding.parse(self.encoding)
        self.goal = GoalMode(self.goal)
        self.mode = TrainMode(self.mode)
        _at_least_one(self, "stride", "views", "candidates", "save_every", "keep_checkpoints")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.gripper_frames is not None and self.gripper_frames < 1:
            raise ConfigError(f"gripper_frames must be >= 1 or None, got {self.gripper_frames}")
        if self.gripper_delay < 0:
            raise ConfigError(f"gripper_delay must be >= 0, got {self.gripper_delay}")
        if self.gripper_weight < 0:
            raise ConfigError(f"gripper_weight must be >= 0, got {self.gripper_weight}")

    def folder(self, method: str) -> Path:
        """The run folder: --out, else runs/<method>."""
        return Path(self.out) if self.out is not None else Path("runs") / method


@dataclass
class OptimConfig:
    """Adam on minibatches of training transitions."""

    epochs: int = 500
    """Passes over the training transitions (paper: 500 for LMLS and IBC, 200 for BC)."""
    batch_size: int = 64
    """Transitions per step (paper: 64)."""
    lr: float = 1e-3
    """Adam learning rate (paper: 1e-3)."""

    def __post_init__(self) -> None:
        _at_least_one(self, "epochs", "batch_size")
        if self.lr <= 0:
            raise ConfigError(f"lr must be > 0, got {self.lr}")


# --- LMLS ----------------------------------------------------------------------------------------------------


@dataclass
class SamplerConfig:
    """Where the InfoNCE negatives come from."""

    negatives: int = 4096
    """M, negative actions per sample (paper: 4096); the pool size in pool mode."""
    negative_mode: NegativeMode = NegativeMode.DATASET
    """Where negatives come from: dataset (paper) or pool (authors' code)."""
    shared_negatives: bool = False
    """Dataset mode: one draw of M negatives for the whole batch (F's action share is computed M times, not B x M)."""
    episode_negatives: int = 0
    """Dataset mode: how many of each sample's M negatives are actions of its own episode (hard
    negatives: what the demonstrator did elsewhere in the same scene); the rest come from the whole
    dataset (paper: 0)."""
    view_negatives: int = 0
    """Dataset mode: real frames added to each sample's InfoNCE as negative states beside its M actions:
    frames of other training episodes whose camera was nearest where the goal frame was taken, with the
    gripper in the other state (the empty hand where the goal holds the object). Their logit is
    cos(R(i), R(i_g)), so d learns that the goal's viewpoint alone is not the goal. Needs gripper labels in
    both states (paper: 0)."""

    def __post_init__(self) -> None:
        self.negative_mode = NegativeMode(self.negative_mode)
        _at_least_one(self, "negatives")
        if self.view_negatives < 0:
            raise ConfigError(f"view_negatives must be >= 0, got {self.view_negatives}")
        if self.view_negatives and self.negative_mode is NegativeMode.POOL:
            raise ConfigError("view_negatives needs dataset negatives (not pool mode)")
        if not 0 <= self.episode_negatives <= self.negatives:
            count = self.episode_negatives
            raise ConfigError(f"episode_negatives must be in 0..negatives ({self.negatives}), got {count}")
        if self.episode_negatives and (self.shared_negatives or self.negative_mode is NegativeMode.POOL):
            raise ConfigError("episode_negatives needs per-sample dataset negatives (not shared_negatives, not pool)")


@dataclass
class LossConfig:
    """Weights and temperature of the LMLS loss."""

    distance_weight: float = 1.0
    """lambda_d, weight of the InfoNCE distance loss (paper: 1)."""
    dynamics_weight: float = 1.0
    """lambda_F, weight of the dynamics MSE (paper: 1; 0 is the no-dynamics ablation's training). The MSE is
    torch's MSELoss, as in the authors' code: the mean over the batch and over the embedding's D dimensions, so
    lambda_F = D (128) weights the per-sample squared distance ||F(i_t, a_t) - i_{t+1}||^2."""
    temperature: float = 1.0
    """tau dividing the cosine logits (paper and the authors' code: 1, raw cosines)."""
    chunk: int | None = None
    """Where InfoNCE runs through autograd (on a GPU, under autocast; lmls.training.info_nce), score negatives
    this many at a time, recomputing each chunk in the backward pass, so memory is bounded by batch x chunk x
    hidden instead of batch x M x hidden (None: all at once). The CPU's fused loss holds one block whatever M."""

    def __post_init__(self) -> None:
        if self.temperature <= 0:
            raise ConfigError(f"temperature must be > 0, got {self.temperature}")
        if self.chunk is not None and self.chunk < 1:
            raise ConfigError(f"chunk must be >= 1 or None, got {self.chunk}")
        if self.distance_weight < 0 or self.dynamics_weight < 0:
            raise ConfigError(
                "distance_weight and dynamics_weight must be >= 0, got "
                f"{self.distance_weight} and {self.dynamics_weight}"
            )


@dataclass
class LMLSConfig:
    """Train the LMLS encoder, dynamics F and gripper G with the LMLS loss."""

    method: ClassVar[str] = "lmls"

    run: RunConfig
    """Data, trunk, gripper, checkpoints."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Epochs, batch and learning rate."""
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    """InfoNCE negatives."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Loss weights and temperature."""
    # Scale
    processes: int = 1
    """Local data-parallel processes lmls starts itself (DDP; gloo on CPU, NCCL on GPUs). Under torchrun: 1."""
    dist_timeout: float = 300.0
    """Seconds a collective waits for the other processes before the run fails with an error (never hangs)."""
    precision: Precision = Precision.FP32
    """fp32, or bf16 (autocast; GPUs with bfloat16)."""
    channels_last: bool = False
    """Fine-tune mode on CUDA: channels-last memory format for the trunk's convolutions."""
    compile: bool = False
    """torch.compile the trunk, head and dynamics (in place; checkpoints are unchanged)."""
    loader_workers: int = 0
    """Fine-tune mode: DataLoader processes decoding the next batches' frames while the model trains (streaming;
    use with --no-frame-cache for datasets too large to decode once)."""

    def __post_init__(self) -> None:
        self.precision = Precision(self.precision)
        if self.loader_workers < 0:
            raise ConfigError(f"loader_workers must be >= 0, got {self.loader_workers}")
        if self.processes < 1 or self.dist_timeout <= 0:
            raise ConfigError(f"processes must be >= 1 and dist_timeout > 0, got {self.processes}, {self.dist_timeout}")


# --- baselines -----------------------------------------------------------------------------------------------


@dataclass
class BCConfig:
    """Behaviour cloning: regress a_t from (I_t, I_g) with MSE (paper's baseline: 200 epochs)."""

    method: ClassVar[str] = "bc"

    run: RunConfig
    """Data, trunk, gripper, checkpoints."""
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(epochs=200))
    """Epochs (paper: 200), batch and learning rate."""


@dataclass
class IBCConfig:
    """Implicit BC: an energy over actions, InfoNCE against sampled counter-examples (paper's baseline)."""

    method: ClassVar[str] = "ibc"

    run: RunConfig
    """Data, trunk, gripper, checkpoints."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Epochs (paper: 500), batch and learning rate."""
    negatives: int = 4096
    """Counter-example actions per sample, drawn from the training actions (paper: 4096)."""
    shared_negatives: bool = True
    """Draw one set of counter-examples per batch and share it rather than one set per sample."""
    temperature: float = 1.0
    """tau dividing the energies' cosines (paper: 1, raw cosines)."""

    def __post_init__(self) -> None:
        _at_least_one(self, "negatives")
        if self.temperature <= 0:
            raise ConfigError(f"temperature must be > 0, got {self.temperature}")


@dataclass
class IQLConfig:
    """Offline RL baseline: IQL (d3rlpy) on trunk embeddings with the paper's sparse event rewards."""

    method: ClassVar[str] = "iql"

    run: RunConfig
    """Data (it must hold the simulator state the rewards come from), trunk, gripper. IQL trains on the frozen
    trunk's centre views and fits G by itself beforehand, so the augmentations, gripper_weight and
    embedding_dim do not apply; its checkpoints follow the run's schedule, one per epoch of steps_per_epoch."""
    steps: int = 500_000
    """Gradient steps (paper: 500k)."""
    steps_per_epoch: int = 10_000
    """Gradient steps per epoch: a line of metrics.jsonl and a resumable checkpoint after each."""
    batch_size: int = 256
    """Transitions per step (d3rlpy's default)."""
    lr: float = 3e-4
    """Actor and critic Adam learning rate (d3rlpy's default)."""
    gamma: float = 0.99
    """Discount per transition."""
    expectile: float = 0.7
    """IQL's value expectile (IQL paper: 0.7)."""
    weight_temp: float = 3.0
    """IQL's advantage temperature for the actor (IQL paper: 3)."""
    pca_dim: int = 128
    """Principal components kept per image (at least the feature count: the standardised features themselves)."""
    reach_radius: float = 0.05
    """Metres between end effector and object that count as reaching it."""
    reach_reward: float = 1.0
    """Reward for reaching the object (paper: +1)."""
    goal_reward: float = 2.0
    """Reward for solving the task (paper: +2)."""

    def __post_init__(self) -> None:
        _at_least_one(self, "steps", "steps_per_epoch", "batch_size", "pca_dim")
        if self.reach_radius <= 0 or not 0 < self.gamma <= 1 or self.lr <= 0:
            raise ConfigError(
                f"reach_radius must be > 0, gamma in (0, 1] and lr > 0, got {self.reach_radius}, {self.gamma} and "
                f"{self.lr}"
            )
        if self.run.mode is not TrainMode.FROZEN:
            raise ConfigError("IQL trains on frozen trunk features only; leave --mode at frozen")

    @property
    def epochs(self) -> int:
        """Epochs of steps_per_epoch gradient steps (the last one shorter when steps is not a multiple)."""
        return -(-self.steps // self.steps_per_epoch)
        if self.run.goal is not GoalMode.LAST:
            raise ConfigError(
                "IQL's goal is the episode's last frame, which its rewards refer to; leave --goal at last"
            )


# --- representation ------------------------------------------------------------------------------------------


@dataclass
class PretrainConfig:
    """Pre-train a ResNet-18 trunk with a time-contrastive (R3M-style) objective."""

    datasets: Annotated[list[Path], tyro.conf.Positional]
    """Datasets of tasks other than the one you will evaluate on."""
    out: Path = Path("runs/pretrain")
    """Output folder: trunk.safetensors, config.json, metrics.jsonl."""
    steps: int = 1000
    """Optimisation steps."""
    batch_size: int = 32
    """Anchors per step (each brings a positive and a hard negative: 3 images)."""
    lr: float = 1e-4
    """Adam learning rate (R3M: 1e-4)."""
    window: int = 3
    """Positives lie 1..window (sub-sampled) frames after the anchor; hard negatives at least 3 x window."""
    stride: int = 1
    """Sub-sample the episodes' frames by this."""
    l1_weight: float = 1e-5
    """Weight of the L1 penalty on embeddings (R3M: 1e-5)."""
    l2_weight: float = 1e-5
    """Weight of the L2 penalty on embeddings (R3M: 1e-5)."""
    init: TrunkWeights = TrunkWeights.RANDOM
    """Starting weights: random, or torchvision/r3m/lmls with --init-path."""
    init_path: Path | None = None
    """Local file of the starting weights."""
    seed: int = 0
    """Seed of sampling, augmentation and initialisation."""
    device: str = "auto"
    """cuda, cpu, or auto."""
    progress: bool = True
    """Show a progress bar."""
    cache_dir: Path | None = None
    """Where decoded-frame caches live."""
    augment: AugmentConfig = field(default_factory=lambda: AugmentConfig(input_size=128))
    """Input size and augmentations (128 px keeps a CPU run to minutes)."""

    def __post_init__(self) -> None:
        if not self.datasets:
            raise ConfigError("pretrain needs at least one dataset")
        _at_least_one(self, "steps", "batch_size", "window", "stride")
