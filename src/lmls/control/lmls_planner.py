"""The LMLS controller: a one-step shooting planner in embedding space (paper, Sec. 3.3).

    C_g(i) = d(i, i_g) = -cos(i, i_g)
    a*_t = argmin over candidates a_1..a_N of C_g(F(i_t, a))
    (horizon H > 1: the first action of the random sequence a_1..a_H minimising sum_k C_g(F^k(i_t, a_1..a_k)))
    stop when C_g(i_t) < lambda (or by `lmls.control.stop_test`'s tests on the episode's own distances);
    close the gripper when G(i_t) > threshold

The candidates are N actions from the training data, stored with the checkpoint
(or a user's grid). Their share of F's first layer is computed once, so a step
costs one encoder pass plus one batched pass of F's last two layers over N.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from lmls import geometry
from lmls.control.config import PlannerConfig
from lmls.control.controller import Action, check_images
from lmls.control.gripper_rule import GripperPatience, GripperRule
from lmls.control.image_features import ImageFeatures, checkpoint_calibration
from lmls.control.stop_test import StopTest
from lmls.errors import ConfigError
from lmls.models.checkpoint import load_checkpoint
from lmls.models.lmls_model import LMLSModel

__all__ = ["LMLSController"]


class LMLSController:
    """Plans with a trained LMLSModel; answers the Controller interface."""

    def __init__(
        self,
        model: LMLSModel,
        candidates: torch.Tensor,
        model_info: dict,
        config: PlannerConfig,
        gripper: GripperRule | None = None,
        calibration: torch.Tensor | None = None,
    ) -> None:
        self.model = model.eval()
        self.config = config
        self._stop = StopTest.of(config).start()  # reset() starts it again for each episode
        self._patience = GripperPatience(config.gripper_patience)  # reset() opens it for each episode
        self.report_candidates = False
        """Whether act() adds every candidate's predicted distance to its info (`candidate_distances`: a Rerun
        view's, and `--true-dynamics`'s comparison of F with the images the candidates reach)."""
        self.info = model_info
        self.encoding = geometry.ActionEncoding.parse(model_info["encoding"])
        self.device = next(model.parameters()).device
        if config.grid is not None:
            candidates = self._grid_candidates(config, model_info)
        if config.candidates is not None and config.candidates < len(candidates):
            rows = np.random.default_rng(config.candidate_seed).choice(
                len(candidates), config.candidates, replace=False
            )
            candidates = candidates[torch.from_numpy(np.sort(rows))]
        self.candidates = candidates.to(self.device)
        self.step_size = config.step_size if config.step_size is not None else float(model_info["median_step_m"])
        self.image_shape = tuple(model_info["image_shape"])
        self.gripper = gripper or GripperRule()
        """How the gripper is decided: by G, unless the checkpoint holds a constant (`GripperRule.of`)."""
        with torch.no_grad():
            self._candidate_features = model.dynamics.action_features(self.candidates)  # (N, hidden)
        self._rng = torch.Generator(device="cpu").manual_seed(config.candidate_seed)
        self.images = ImageFeatures(model.trunk, model_info, self.device, config.encoder, calibration)

    @staticmethod
    def _grid_candidates(config: PlannerConfig, model_info: dict) -> torch.Tensor:
        encoding = geometry.ActionEncoding.parse(model_info["encoding"])
        if encoding is geometry.ActionEncoding.MATRIX:
            raise ConfigError("a translation grid needs a translation or direction model, not matrix")
        extent = config.grid_extent if config.grid_extent is not None else 1.5 * float(model_info["median_step_m"])
        axis = np.linspace(-extent, extent, config.grid)
        points = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
        if encoding is geometry.ActionEncoding.DIRECTION:
            points = geometry.encode_action(geometry.decode_action(points, "translation"), "direction")
            points = np.unique(points[np.linalg.norm(points, axis=1) > 0].round(9), axis=0)
        return torch.from_numpy(points.astype(np.float32))

    @classmethod
    def from_pretrained(
        cls, path: Path | str, config: PlannerConfig | None = None, device: str | torch.device = "cpu"
    ) -> LMLSController:
        """The controller of a checkpoint folder (or a run folder's checkpoints/last)."""
        model, candidates, saved = load_checkpoint(Path(path), device)
        config = config or PlannerConfig()
        calibration = checkpoint_calibration(saved, config.encoder)
        return cls(model, candidates, saved["model"], config, GripperRule.of(saved), calibration)

    def reset(self, seed: int | None = None) -> None:
        self.images.reset()
        self._stop = StopTest.of(self.config).start()
        self._patience.reset()
        if seed is not None:  # multi-step sequences drawn per episode, independent of episode order
            self._rng.manual_seed(int(np.random.SeedSequence([self.config.candidate_seed, seed]).generate_state(1)[0]))

    @torch.no_grad()
    def encode(self, image: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(unit embedding (1, D), trunk features (1, F)) of one image."""
        features = self.images(image)
        return self.model.head(features), features

    @torch.no_grad()
    def goal_embedding(self, goal_image: np.ndarray) -> torch.Tensor:
        """i_g (1, D), from the goal's trunk features (computed once per distinct goal image)."""
        return self.model.head(self.images.goal(goal_image))

    @torch.no_grad()
    def scores(self, embedding: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """C_g(F(i_t, a)) for every candidate: (N,)."""
        predicted = self.model.dynamics.forward_candidates(embedding, self._candidate_features)[0]  # (N, D)
        return -(predicted @ goal[0])

    @torch.no_grad()
    def plan(self, embedding: torch.Tensor, goal: torch.Tensor) -> tuple[int, float]:
        """(index of the candidate to execute, the distance to the goal its plan predicts at the plan's end)."""
        if self.config.horizon == 1:
            scores = self.scores(embedding, goal)
            best = int(torch.argmin(scores))
            return best, float(scores[best])
        count, steps = self.config.sequences, self.config.horizon
        choices = torch.randint(0, len(self.candidates), (count, steps), generator=self._rng).to(self.device)
        state = embedding.expand(count, -1)
        total = torch.zeros(count, device=self.device)
        for step in range(steps):  # z_{k+1} = F(z_k, a_k), all sequences at once
            state = self.model.dynamics.forward_features(state, self._candidate_features[choices[:, step]])
            final = -(state @ goal[0])  # (S,)
            total += final
        best = int(torch.argmin(total if self.config.horizon_cost == "sum" else final))
        return int(choices[best, 0]), float(final[best])

    @torch.no_grad()
    def image_distances(self, images: np.ndarray, goal_image: np.ndarray) -> np.ndarray:
        """d(i, i_g) = -cos(i, i_g) of each of a batch of images (B, H, W, 3): (B,), the learned distance of
        images themselves (no F)."""
        embeddings = self.model.head(self.images.batch(images))
        return (-(embeddings @ self.goal_embedding(goal_image)[0])).cpu().numpy()

    def candidate_motion(self, index: int) -> np.ndarray:
        """(4, 4) camera-frame motion of candidate `index`."""
        chosen = self.candidates[index].cpu().numpy().astype(np.float64)
        return geometry.decode_action(chosen, self.encoding, step_size=self.step_size)

    @torch.no_grad()
    def act(self, image: np.ndarray, goal_image: np.ndarray) -> Action:
        check_images(image, goal_image, self.image_shape)
        goal = self.goal_embedding(goal_image)
        embedding, features = self.encode(image)
        distance = float(-(embedding[0] @ goal[0]))
        best, predicted = self.plan(embedding, goal)
        motion = self.candidate_motion(best)
        done = self._stop.update(distance)
        info = {"distance": distance, "predicted_distance": predicted, "candidate": best}
        if self.report_candidates:  # every candidate's one-step predicted distance, for a view of the choice
            info["candidate_distances"] = self.scores(embedding, goal).cpu().numpy()
        gripper = self.gripper.decide(
            lambda: self.model.gripper_logits(features), self.config.gripper_threshold, info, self._patience
        )
        return Action(motion=motion, gripper_close=gripper, done=done, info=info)
