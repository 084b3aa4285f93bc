"""The baselines as controllers: BC, IBC and IQL behind the same `act(image, goal_image)` as LMLS.

Each encodes the current image every step and the goal image once (the same
trunk and centre view as in training), decides an action in the training
encoding, and closes the gripper when its classifier G says so.

    BC   a = pi(f_t, f_g)
    IBC  a = argmin_a E(a | f_t, f_g): derivative-free optimisation (the IBC paper's: uniform samples
         in the training actions' bounds, then `dfo_iterations` rounds of resampling by softmax(-E)
         with Gaussian noise shrinking by `dfo_shrink`), or the argmin over the stored training actions
    IQL  a = the mean of d3rlpy's actor at s = [P f_t; P f_g]
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np
import torch

from lmls import geometry
from lmls.control.config import PlannerConfig, PolicyConfig
from lmls.control.controller import Action, check_images
from lmls.control.gripper_rule import GripperPatience, GripperRule
from lmls.control.image_features import ImageFeatures, checkpoint_calibration

__all__ = ["BCController", "IBCController", "IQLController"]


class _FeaturePolicy(ABC):
    """What the baselines share: image features, action decoding, the gripper."""

    def __init__(self, network: torch.nn.Module, saved: dict, execution: PlannerConfig, device: torch.device) -> None:
        self.network = network.eval()
        self.execution = execution
        self.info = saved["model"]
        self.encoding = geometry.ActionEncoding.parse(self.info["encoding"])
        step = execution.step_size
        self.step_size = step if step is not None else float(self.info["median_step_m"])
        self.image_shape = tuple(self.info["image_shape"])
        self.gripper = GripperRule.of(saved)
        self._patience = GripperPatience(execution.gripper_patience)  # reset() opens it for each episode
        self.device = device
        calibration = checkpoint_calibration(saved, execution.encoder)
        self.images = ImageFeatures(network.trunk, self.info, device, execution.encoder, calibration)

    def reset(self, seed: int | None = None) -> None:
        self.images.reset()
        self._patience.reset()

    @abstractmethod
    def decide(self, features: torch.Tensor, goal_features: torch.Tensor) -> np.ndarray:
        """(|a|,) action in the training encoding."""

    @torch.no_grad()
    def act(self, image: np.ndarray, goal_image: np.ndarray) -> Action:
        check_images(image, goal_image, self.image_shape)
        goal = self.images.goal(goal_image)
        features = self.images(image)
        chosen = self.decide(features, goal).astype(np.float64)
        motion = geometry.decode_action(chosen, self.encoding, step_size=self.step_size)
        info: dict = {}
        threshold = self.execution.gripper_threshold
        gripper = self.gripper.decide(lambda: self.network.gripper_logits(features), threshold, info, self._patience)
        return Action(motion=motion, gripper_close=gripper, done=False, info=info)


class BCController(_FeaturePolicy):
    """Behaviour cloning: the regressed action."""

    @classmethod
    def from_pretrained(
        cls, path: Path | str, execution: PlannerConfig | None = None, device: str = "cpu"
    ) -> BCController:
        from lmls.models.checkpoint import load_policy

        network, _, saved = load_policy(path, device)
        return cls(network, saved, execution or PlannerConfig(), torch.device(device))

    def decide(self, features: torch.Tensor, goal_features: torch.Tensor) -> np.ndarray:
        return self.network.actions(features, goal_features)[0].cpu().numpy()


class IBCController(_FeaturePolicy):
    """Implicit BC: the action of lowest energy, by DFO or over the stored training actions."""

    def __init__(
        self,
        network: torch.nn.Module,
        saved: dict,
        execution: PlannerConfig,
        device: torch.device,
        candidates: torch.Tensor,
        config: PolicyConfig,
    ) -> None:
        super().__init__(network, saved, execution, device)
        self.config = config
        self.candidates = candidates.to(device)
        self.low = torch.tensor(self.info["action_low"], dtype=torch.float32, device=device)
        self.high = torch.tensor(self.info["action_high"], dtype=torch.float32, device=device)
        self._rng = torch.Generator(device="cpu").manual_seed(config.dfo_seed)

    @classmethod
    def from_pretrained(
        cls,
        path: Path | str,
        config: PolicyConfig | None = None,
        execution: PlannerConfig | None = None,
        device: str = "cpu",
    ) -> IBCController:
        from lmls.models.checkpoint import load_policy

        network, candidates, saved = load_policy(path, device)
        return cls(
            network, saved, execution or PlannerConfig(), torch.device(device), candidates, config or PolicyConfig()
        )

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        if seed is not None:
            self._rng.manual_seed(int(np.random.SeedSequence([self.config.dfo_seed, seed]).generate_state(1)[0]))

    def dfo(self, embedding: torch.Tensor) -> torch.Tensor:
        """(1, D) image embedding -> (|a|,) the lowest-energy action found by derivative-free optimisation."""
        config, span = self.config, self.high - self.low
        count = config.dfo_samples
        samples = self.low + span * torch.rand(count, len(span), generator=self._rng).to(self.device)
        sigma = config.dfo_noise * span
        for _ in range(config.dfo_iterations):
            energies = self.network.energies(embedding, samples)[0]
            picks = torch.multinomial(torch.softmax(-energies, 0).cpu(), count, replacement=True, generator=self._rng)
            noise = torch.randn(count, len(span), generator=self._rng).to(self.device) * sigma
            samples = torch.minimum(torch.maximum(samples[picks.to(self.device)] + noise, self.low), self.high)
            sigma = sigma * config.dfo_shrink
        return samples[torch.argmin(self.network.energies(embedding, samples)[0])]

    def decide(self, features: torch.Tensor, goal_features: torch.Tensor) -> np.ndarray:
        embedding = self.network.image_embedding(features, goal_features)
        if self.config.ibc_inference == "dataset":
            best = self.candidates[torch.argmin(self.network.energies(embedding, self.candidates)[0])]
        else:
            best = self.dfo(embedding)
        return best.cpu().numpy()


class IQLController(_FeaturePolicy):
    """Offline RL: d3rlpy's IQL actor on [P f_t; P f_g]."""

    def __init__(
        self, network: torch.nn.Module, saved: dict, execution: PlannerConfig, device: torch.device, algo: object
    ) -> None:
        super().__init__(network, saved, execution, device)
        self.algo = algo

    @classmethod
    def from_pretrained(
        cls, path: Path | str, execution: PlannerConfig | None = None, device: str = "cpu"
    ) -> IQLController:
        from lmls.models.checkpoint import load_iql

        network, algo, _, saved = load_iql(path, device)
        return cls(network, saved, execution or PlannerConfig(), torch.device(device), algo)

    def decide(self, features: torch.Tensor, goal_features: torch.Tensor) -> np.ndarray:
        observation = self.network.observe(features, goal_features).cpu().numpy().astype(np.float32)
        return np.asarray(self.algo.predict(observation))[0]  # type: ignore[attr-defined]
