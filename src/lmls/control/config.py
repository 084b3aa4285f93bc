"""How controllers decide, torch-free (the CLI builds `lmls eval --help` from these)."""

from __future__ import annotations

from dataclasses import dataclass

from lmls.errors import ConfigError
from lmls.models.config import EncoderPath

__all__ = ["PlannerConfig", "PolicyConfig"]


@dataclass
class PlannerConfig:
    """How the LMLS planner picks actions."""

    candidates: int | None = None
    """Use this many of the checkpoint's candidate actions (None: all, paper: 4096)."""
    stop_distance: float | None = None
    """lambda: report done when d(i_t, i_g) = -cos < this, in [-1, 1] (None: no threshold; the paper stops at a
    threshold it does not give, the authors' code never stops). With stop_patience or stop_rise, the level
    below which those may end the episode. Choose the stop on val evaluations with `lmls stop-rule`."""
    stop_patience: int | None = None
    """Report done once d(i_t, i_g) has not reached a new low of the episode for this many steps (None: off)."""
    stop_rise: float | None = None
    """Report done once d(i_t, i_g) is this far above its lowest value of the episode, in cosine units (None:
    off)."""
    gripper_threshold: float = 0.5
    """Close the gripper when G's probability exceeds this."""
    gripper_patience: int = 1
    """Controller steps in a row G must decide the other state before the gripper changes to it (1: at once, as
    the paper decides at every step). Meanwhile the hand goes on as planned, so a grasp closes lower on the
    object. Applies where G decides, not to a gripper held in one state (`lmls.control.gripper_rule`)."""
    step_size: float | None = None
    """Metres per step for direction-encoded actions (None: the median training step; authors: 0.04)."""
    candidate_seed: int = 0
    """Seed of the candidate subsample."""
    horizon: int = 1
    """Steps planned ahead: 1 is the paper's greedy planner; > 1 rolls random candidate sequences out
    through F and executes the first action of the sequence that horizon_cost scores best."""
    sequences: int = 1024
    """Random candidate sequences scored per step when horizon > 1."""
    horizon_cost: str = "sum"
    """How a sequence is scored when horizon > 1: sum (the distance to the goal of every state it predicts, as
    shooting MPC does, so its first action must itself approach the goal) or final (its last predicted state
    only: a sequence's order barely matters, so the executed first action is barely chosen)."""
    encoder: EncoderPath = "traced"
    """How the trunk runs on a CPU: traced (traced and frozen, batch norm folded into the convolutions),
    eager (the plain fp32 module, the reference), channels-last (eager fp32 in NHWC memory), compile
    (torch.compile with inductor; compiles at start-up), bf16 (channels-last under bf16 autocast; a CPU
    without AVX-512 BF16 or AMX runs channels-last fp32 instead, and says so) or int8 (post-training
    quantization calibrated on 64 of the checkpoint's training frames, then compiled; needs lmls[int8]
    and the training dataset). On a GPU, traced runs eager. The script
    benchmarks/bench_encoder_decisions.py compares each path's decisions with eager's."""
    grid: int | None = None
    """Replace the candidates by a grid of grid^3 translations (odd counts include zero motion)."""
    grid_extent: float | None = None
    """Half-width of the grid, metres per axis (None: 1.5 x the median training step)."""
    neighbours: int = 16
    """Distance-only controller (`--controller neighbours`): recorded training states nearest the current one
    whose recorded next states it scores against the goal."""

    def __post_init__(self) -> None:
        if self.candidates is not None and self.candidates < 1:
            raise ConfigError(f"candidates must be >= 1, got {self.candidates}")
        if self.horizon_cost not in ("sum", "final"):
            raise ConfigError(f"horizon_cost must be sum or final, got {self.horizon_cost!r}")
        if self.horizon < 1 or self.sequences < 1:
            raise ConfigError(f"horizon and sequences must be >= 1, got {self.horizon} and {self.sequences}")
        if self.grid is not None and self.grid < 2:
            raise ConfigError(f"grid must be >= 2 points per axis, got {self.grid}")
        if self.neighbours < 1:
            raise ConfigError(f"neighbours must be >= 1, got {self.neighbours}")
        if self.stop_patience is not None and self.stop_patience < 1:
            raise ConfigError(f"stop_patience must be >= 1 steps, got {self.stop_patience}")
        if self.stop_rise is not None and not self.stop_rise > 0:
            raise ConfigError(f"stop_rise must be > 0, got {self.stop_rise}")
        if not 0.0 < self.gripper_threshold < 1.0:
            raise ConfigError(f"gripper_threshold must be in (0, 1), got {self.gripper_threshold}")
        if self.gripper_patience < 1:
            raise ConfigError(f"gripper_patience must be >= 1 steps, got {self.gripper_patience}")


@dataclass
class PolicyConfig:
    """How IBC picks its action (the gripper threshold, step size and trunk tracing are the planner's)."""

    ibc_inference: str = "dfo"
    """IBC: dfo (derivative-free optimisation, the IBC paper) or dataset (argmin over stored training actions)."""
    dfo_samples: int = 16384
    """IBC DFO: action samples per round (IBC paper: 16384)."""
    dfo_iterations: int = 3
    """IBC DFO: resampling rounds (IBC paper: 3)."""
    dfo_noise: float = 0.33
    """IBC DFO: initial noise, as a fraction of each action dimension's training range (IBC paper: 0.33)."""
    dfo_shrink: float = 0.5
    """IBC DFO: noise factor per round (IBC paper: 0.5)."""
    dfo_seed: int = 0
    """IBC DFO: seed of the samples (reseeded per episode)."""

    def __post_init__(self) -> None:
        if self.ibc_inference not in ("dfo", "dataset"):
            raise ConfigError(f"ibc_inference must be dfo or dataset, got {self.ibc_inference!r}")
        if self.dfo_samples < 1 or self.dfo_iterations < 0 or not 0 < self.dfo_shrink <= 1:
            raise ConfigError("dfo_samples must be >= 1, dfo_iterations >= 0 and dfo_shrink in (0, 1]")
