"""The distance-only planner of the no-dynamics ablation: candidate next states come from the data, not from F.

    N(i_t) = the k training transitions (i_j, a_j, i_j+1) whose i_j is nearest i_t (cosine)
    a*_t = a_j*,  j* = argmin over j in N(i_t) of d(i_j+1, i_g) = -cos(i_j+1, i_g)

The planner never calls the dynamics model: it scores recorded next states
with the distance directly (the issue's reading of the paper's "no dynamics"
ablation, which is closest to Hahn et al.'s distance-only navigation). The
memory is every transition of the checkpoint's training episodes, embedded
once with the checkpoint's encoder (from the trunk feature cache when the run
was frozen, so it costs a head pass).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from lmls import geometry
from lmls.control.config import PlannerConfig
from lmls.control.controller import Action, check_images
from lmls.control.gripper_rule import GripperPatience, GripperRule
from lmls.control.image_features import ImageFeatures, checkpoint_calibration, training_run
from lmls.control.stop_test import StopTest
from lmls.errors import ConfigError
from lmls.models.checkpoint import load_checkpoint
from lmls.models.lmls_model import LMLSModel

if TYPE_CHECKING:
    from lmls.data.transitions import TransitionIndex

__all__ = ["NeighbourController", "TransitionMemory", "embedded_transitions", "transition_memory"]


class TransitionMemory:
    """Embedded training transitions: now (M, D), next (M, D) unit embeddings and their actions (M, |a|)."""

    def __init__(self, now: torch.Tensor, after: torch.Tensor, actions: torch.Tensor) -> None:
        if not len(now) == len(after) == len(actions) or len(now) == 0:
            raise ConfigError(
                f"a transition memory needs as many (>= 1) current embeddings, next embeddings and actions; "
                f"got {len(now)}, {len(after)} and {len(actions)}"
            )
        self.now, self.after, self.actions = now, after, actions

    def __len__(self) -> int:
        return len(self.now)


@torch.no_grad()
def embedded_transitions(
    model: LMLSModel, saved: dict, device: torch.device, held_out: bool = False, batch: int = 512
) -> tuple[TransitionIndex, torch.Tensor, torch.Tensor]:
    """(index, now (M, D), next (M, D)): a checkpoint's training (or held-out) transitions, embedded with its model.

    The episodes are the run's own split (its config names the dataset, seed and validation share).
    """
    from lmls.data.config import AugmentConfig
    from lmls.data.dataset import EpisodeDataset
    from lmls.data.transitions import TransitionIndex, split_episodes
    from lmls.data.trunk_features import TrunkFeatures

    train, dataset = training_run(saved, "the run's transitions are read from it")
    frozen = train["mode"] == "frozen"
    cache_dir = Path(train["cache_dir"]) if train.get("cache_dir") else None
    with EpisodeDataset(
        dataset, stride=int(train["stride"]), frame_cache=bool(train["frame_cache"]) and not frozen,
        cache_dir=cache_dir, progress=False,
    ) as ds:  # fmt: skip
        split = split_episodes(ds.num_episodes, float(train["val_fraction"]), int(train["seed"]))
        index = TransitionIndex(ds, split[1] if held_out else split[0], saved["model"]["encoding"])
        features = TrunkFeatures(  # centre views only: the cache's shared store, which training built
            ds, model.trunk, AugmentConfig(**train["augment"]), frozen, views=0, seed=int(train["seed"]),
            device=device, cache_dir=cache_dir, progress=False, encoder=train.get("feature_encoder", "traced"),
        )  # fmt: skip
        # every frame once (a transition's next frame is the following one's current frame)
        frames, rows = np.unique(np.concatenate([index.frame, index.next_frame]), return_inverse=True)
        generator = torch.Generator().manual_seed(0)  # unused: the centre view has no random draws
        embedded = torch.cat(
            [model.head(features(frames[s : s + batch], generator, train=False)) for s in range(0, len(frames), batch)]
        )
    now, after = embedded[torch.from_numpy(rows)].split(len(index))
    return index, now, after


def transition_memory(model: LMLSModel, saved: dict, device: torch.device, batch: int = 512) -> TransitionMemory:
    """The training transitions of a checkpoint, embedded with its model (the distance-only planner's memory)."""
    index, now, after = embedded_transitions(model, saved, device, batch=batch)
    return TransitionMemory(now, after, torch.from_numpy(index.actions).to(device))


class NeighbourController:
    """Plans without F over a TransitionMemory; answers the Controller interface."""

    def __init__(
        self,
        model: LMLSModel,
        memory: TransitionMemory,
        model_info: dict,
        config: PlannerConfig,
        gripper: GripperRule | None = None,
        calibration: torch.Tensor | None = None,
    ) -> None:
        self.model = model.eval()
        self.memory = memory
        self.config = config
        self._stop = StopTest.of(config).start()  # reset() starts it again for each episode
        self._patience = GripperPatience(config.gripper_patience)  # reset() opens it for each episode
        self.encoding = geometry.ActionEncoding.parse(model_info["encoding"])
        self.device = next(model.parameters()).device
        self.step_size = config.step_size if config.step_size is not None else float(model_info["median_step_m"])
        self.image_shape = tuple(model_info["image_shape"])
        self.gripper = gripper or GripperRule()
        """How the gripper is decided: by G, unless the checkpoint holds a constant (`GripperRule.of`)."""
        self.images = ImageFeatures(model.trunk, model_info, self.device, config.encoder, calibration)

    @classmethod
    def from_pretrained(
        cls, path: Path | str, config: PlannerConfig | None = None, device: str | torch.device = "cpu"
    ) -> NeighbourController:
        """The distance-only controller of an LMLS checkpoint, its memory read from the run's dataset."""
        model, _, saved = load_checkpoint(Path(path), device)
        memory = transition_memory(model, saved, torch.device(device))
        config = config or PlannerConfig()
        calibration = checkpoint_calibration(saved, config.encoder)
        return cls(model, memory, saved["model"], config, GripperRule.of(saved), calibration)

    def reset(self, seed: int | None = None) -> None:
        self.images.reset()
        self._stop = StopTest.of(self.config).start()
        self._patience.reset()

    @torch.no_grad()
    def plan(self, embedding: torch.Tensor, goal: torch.Tensor) -> tuple[int, float]:
        """(memory row to execute, the distance of its recorded next state to the goal)."""
        k = min(self.config.neighbours, len(self.memory))
        near = torch.topk(self.memory.now @ embedding[0], k).indices  # the k most similar recorded states
        scores = -(self.memory.after[near] @ goal[0])
        best = int(torch.argmin(scores))
        return int(near[best]), float(scores[best])

    @torch.no_grad()
    def act(self, image: np.ndarray, goal_image: np.ndarray) -> Action:
        check_images(image, goal_image, self.image_shape)
        goal = self.model.head(self.images.goal(goal_image))
        features = self.images(image)
        embedding = self.model.head(features)
        distance = float(-(embedding[0] @ goal[0]))
        row, predicted = self.plan(embedding, goal)
        chosen = self.memory.actions[row].cpu().numpy().astype(np.float64)
        motion = geometry.decode_action(chosen, self.encoding, step_size=self.step_size)
        done = self._stop.update(distance)
        info = {"distance": distance, "predicted_distance": predicted, "candidate": row}
        gripper = self.gripper.decide(
            lambda: self.model.gripper_logits(features), self.config.gripper_threshold, info, self._patience
        )
        return Action(motion=motion, gripper_close=gripper, done=done, info=info)
