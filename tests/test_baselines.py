"""The baselines: BC, IBC and IQL train on lmls datasets, resume, reload, act, and fail clearly."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lmls.config_io import flat_config
from lmls.control.baseline_controllers import BCController, IBCController, IQLController
from lmls.control.config import PlannerConfig, PolicyConfig
from lmls.control.loading import checkpoint_method, load_controller
from lmls.data.config import AugmentConfig
from lmls.data.dataset import EpisodeDataset
from lmls.data.episode import Episode
from lmls.errors import ConfigError, DatasetError, LmlsError
from lmls.methods import METHODS
from lmls.models.checkpoint import load_checkpoint, load_iql
from lmls.models.config import EncoderConfig
from lmls.training.config import BCConfig, IBCConfig, IQLConfig
from lmls.training.iql import event_rewards, train_iql

from conftest import assert_same_weights, frame_pattern, make_episode, random_trajectory, write_dataset


def train_policy(config):
    """BC or IBC, through the method registry (what lmls train --method runs)."""
    return METHODS.get(config.method).train(config)


def sim_like_episode(length: int, seed: int, reach_at: int, solved_at: int) -> Episode:
    """An episode whose stored simulator state reaches the object at `reach_at` and solves at `solved_at`."""
    rng = np.random.default_rng(seed)
    state = np.zeros((length, 39), np.float32)
    state[:, 4:7] = [0.0, 0.6, 0.02]  # the object
    state[:, 0:3] = state[:, 4:7] + [0.0, 0.0, 0.2]  # the hand, 0.2 m above it
    state[reach_at:, 0:3] = state[reach_at:, 4:7] + [0.0, 0.0, 0.03]
    success = np.arange(length) >= solved_at - 1  # row j: solved after step j
    return Episode(
        images={"wrist": np.stack([frame_pattern(seed * 100 + t, 32, 32) for t in range(length)])},
        camera_poses=random_trajectory(length, rng),
        task="push",
        gripper_labels=(np.arange(length) >= reach_at).astype(np.int64),
        success=True,
        extras={"observation.environment_state": state, "next.success": success},
        info={"name": f"sim-like-{seed}", "seed": seed},
    )


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("baselines") / "ds"
    return write_dataset(root, [sim_like_episode(14, k, reach_at=6, solved_at=11) for k in range(6)])


def _settings(dataset: Path, out: Path, **overrides: object) -> dict:
    base = {
        "dataset": dataset,
        "out": out,
        "epochs": 3,
        "batch_size": 8,
        "views": 2,
        "candidates": 32,
        "progress": False,
        "cache_dir": out.parent / "cache",
        "augment": AugmentConfig(input_size=32),
        "val_fraction": 0.2,
    }
    return base | overrides


def bc_config(dataset: Path, out: Path, **overrides: object) -> BCConfig:
    return flat_config(BCConfig, **_settings(dataset, out, **overrides))


def ibc_config(dataset: Path, out: Path, **overrides: object) -> IBCConfig:
    return flat_config(IBCConfig, **_settings(dataset, out, negatives=64, temperature=0.1, **overrides))


def test_bc_learns_reloads_and_acts(dataset: Path, tmp_path: Path) -> None:
    result = train_policy(bc_config(dataset, tmp_path / "bc", epochs=40, lr=3e-3))
    lines = [json.loads(line) for line in (tmp_path / "bc" / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["train/loss_action"] < 0.5 * lines[0]["train/loss_action"]  # it fits the actions
    assert {"val/loss", "val/gripper_accuracy", "train/gripper_loss"} <= set(lines[-1])
    assert checkpoint_method(result.checkpoint) == "bc"
    controller = load_controller(tmp_path / "bc")
    assert isinstance(controller, BCController)
    image = frame_pattern(3, 32, 32)
    action = controller.act(image, frame_pattern(9, 32, 32))
    assert action.motion.shape == (4, 4) and isinstance(action.gripper_close, bool)
    # the action executed is the network's own output, decoded as a translation
    f, g = controller.images(image), controller.images.goal(frame_pattern(9, 32, 32))
    with torch.no_grad():
        expected = controller.network.actions(f, g)[0].numpy()
    np.testing.assert_allclose(action.motion[:3, 3], expected, atol=1e-6)
    with pytest.raises(LmlsError, match="a bc checkpoint, not an LMLS model"):
        load_checkpoint(tmp_path / "bc")


def test_bc_resume_gives_the_same_weights_as_an_uninterrupted_run(dataset: Path, tmp_path: Path) -> None:
    train_policy(bc_config(dataset, tmp_path / "straight", epochs=4))
    train_policy(bc_config(dataset, tmp_path / "resumed", epochs=2))
    train_policy(bc_config(dataset, tmp_path / "resumed", epochs=4))
    assert_same_weights(tmp_path / "straight", tmp_path / "resumed")
    state = torch.load(tmp_path / "resumed" / "checkpoints" / "last" / "training_state.pt", weights_only=False)
    assert state["optimizer"]["param_groups"][0]["fused"]  # lmls.training.optim.adam, through the resume
    with pytest.raises(ConfigError, match="different lr"):
        train_policy(bc_config(dataset, tmp_path / "resumed", epochs=5, lr=0.5))
    with pytest.raises(ConfigError, match="holds a bc run, not ibc"):
        train_policy(ibc_config(dataset, tmp_path / "resumed"))


def test_a_bc_run_from_before_an_option_existed_still_resumes(dataset: Path, tmp_path: Path) -> None:
    """BC and IBC share `lmls train`'s resume rule: an option added later must be at its default."""
    from lmls.models.config import EncoderConfig

    train_policy(bc_config(dataset, tmp_path / "bc", epochs=1))
    path = tmp_path / "bc" / "checkpoints" / "last" / "config.json"
    saved = json.loads(path.read_text())
    del saved["config"]["run"]["encoder"]["std_floor"]
    path.write_text(json.dumps(saved))
    with pytest.raises(ConfigError, match="different std_floor"):
        train_policy(bc_config(dataset, tmp_path / "bc", epochs=2, encoder=EncoderConfig(std_floor=0.5)))
    train_policy(bc_config(dataset, tmp_path / "bc", epochs=2))
    assert json.loads(path.read_text())["epoch"] == 2


def test_ibc_learns_and_dfo_finds_low_energy_actions(dataset: Path, tmp_path: Path) -> None:
    train_policy(ibc_config(dataset, tmp_path / "ibc", epochs=30, lr=3e-3))
    lines = [json.loads(line) for line in (tmp_path / "ibc" / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["train/top1"] > lines[0]["train/top1"]
    assert lines[-1]["train/loss_action"] < lines[0]["train/loss_action"]
    dfo = load_controller(tmp_path / "ibc", policy=PolicyConfig(dfo_samples=2048))
    dataset_argmin = load_controller(tmp_path / "ibc", policy=PolicyConfig(ibc_inference="dataset"))
    assert isinstance(dfo, IBCController) and isinstance(dataset_argmin, IBCController)
    image, goal = frame_pattern(2, 32, 32), frame_pattern(12, 32, 32)
    with torch.no_grad():
        embedding = dfo.network.image_embedding(dfo.images(image), dfo.images(goal))
        found = dfo.dfo(embedding)
        energies = dfo.network.energies(embedding, dfo.candidates)[0]
        e_found = dfo.network.energies(embedding, found[None])[0, 0]
    assert torch.all(found >= dfo.low - 1e-6) and torch.all(found <= dfo.high + 1e-6)
    assert e_found <= energies.min() + 0.05  # at least as good as the best stored training action
    chosen = dataset_argmin.act(image, goal).motion[:3, 3]
    best = dataset_argmin.candidates[torch.argmin(energies)].numpy()
    np.testing.assert_allclose(chosen, best, atol=1e-6)
    dfo.reset(seed=5)
    first = dfo.act(image, goal).motion
    dfo.reset(seed=5)
    np.testing.assert_array_equal(dfo.act(image, goal).motion, first)  # reseeded per episode


def test_event_rewards_follow_the_stored_simulator_state(dataset: Path) -> None:
    ds = EpisodeDataset(dataset)
    rewards = event_rewards(ds, 0, reach_radius=0.05, reach=1.0, goal=2.0)
    # transition t reaches state t + 1: reached from state 6, solved from state 11
    np.testing.assert_array_equal(rewards, [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2])
    strided = EpisodeDataset(dataset, stride=3)  # states 3, 6, 9, 12 (of 0, 3, ..., 12)
    np.testing.assert_array_equal(event_rewards(strided, 0, 0.05, 1.0, 2.0), [0, 1, 1, 2])


def test_iql_trains_with_d3rlpy_and_reloads_to_the_same_actions(dataset: Path, tmp_path: Path) -> None:
    config = flat_config(
        IQLConfig,
        dataset=dataset,
        out=tmp_path / "iql",
        steps=30,
        steps_per_epoch=10,
        batch_size=16,
        pca_dim=8,
        views=2,
        candidates=16,
        progress=False,
        cache_dir=tmp_path / "cache",
        augment=AugmentConfig(input_size=32),
        encoder=EncoderConfig(),
    )
    result = train_iql(config)
    assert result.metrics["train/reward_goal_share"] > 0 and "train/critic_loss" in result.metrics
    assert len((tmp_path / "iql" / "metrics.jsonl").read_text().splitlines()) == 3
    controller = load_controller(tmp_path / "iql")
    assert isinstance(controller, IQLController)
    image, goal = frame_pattern(1, 32, 32), frame_pattern(13, 32, 32)
    action = controller.act(image, goal)
    policy, algo, _, saved = load_iql(tmp_path / "iql")
    with torch.no_grad():
        observation = policy.observe(controller.images(image), controller.images(goal)).numpy()
    assert observation.shape == (1, 16) and saved["model"]["observation_dim"] == 16
    np.testing.assert_allclose(action.motion[:3, 3], algo.predict(observation)[0], atol=1e-6)
    before = (tmp_path / "iql" / "checkpoints" / "last" / "model.safetensors").read_bytes()
    assert train_iql(config).epochs == 3  # a finished run is kept as it is
    assert (tmp_path / "iql" / "checkpoints" / "last" / "model.safetensors").read_bytes() == before
    with pytest.raises(ConfigError, match="different expectile"):
        train_iql(dataclasses.replace(config, expectile=0.9))


def iql_config(dataset: Path, out: Path, steps: int = 30) -> IQLConfig:
    settings = _settings(dataset, out, batch_size=16, steps=steps, steps_per_epoch=10, pca_dim=8)
    del settings["epochs"]  # IQL counts gradient steps
    return flat_config(IQLConfig, **settings)


@pytest.mark.parametrize("method", ["bc", "ibc", "iql"])
def test_a_run_killed_mid_epoch_resumes_to_the_weights_of_an_uninterrupted_run(
    method: str, dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every baseline resumes exactly, as LMLS does (tests/test_trainer.py): killed after training its second
    epoch but before checkpointing it, then rerun, it ends with the uninterrupted run's weights, bit for bit."""
    from lmls.training.run import TrainingRun

    def make(out: Path):
        if method == "iql":
            return iql_config(dataset, out)
        maker = bc_config if method == "bc" else ibc_config
        return maker(dataset, out, epochs=3)

    train = train_iql if method == "iql" else train_policy
    train(make(tmp_path / "straight"))
    real, calls = TrainingRun.end_epoch, {"n": 0}

    def dying(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(self, *args, **kwargs)

    monkeypatch.setattr(TrainingRun, "end_epoch", dying)
    with pytest.raises(KeyboardInterrupt):
        train(make(tmp_path / "killed"))
    monkeypatch.setattr(TrainingRun, "end_epoch", real)
    assert json.loads((tmp_path / "killed/checkpoints/last/config.json").read_text())["epoch"] == 1
    train(make(tmp_path / "killed"))
    assert_same_weights(tmp_path / "straight", tmp_path / "killed")


def test_an_iql_run_given_more_steps_continues_a_finished_one(dataset: Path, tmp_path: Path) -> None:
    train_iql(iql_config(dataset, tmp_path / "straight", steps=30))
    train_iql(iql_config(dataset, tmp_path / "longer", steps=20))
    train_iql(iql_config(dataset, tmp_path / "longer", steps=30))
    assert_same_weights(tmp_path / "straight", tmp_path / "longer")
    lines = (tmp_path / "longer" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["epoch"] for line in lines] == [1, 2, 3]


def test_iql_refuses_a_dataset_without_simulator_state(tmp_path: Path) -> None:
    plain = write_dataset(tmp_path / "plain", [make_episode(8, seed=k, size=(32, 32)) for k in range(3)])
    with pytest.raises(DatasetError, match="info.json.*observation.environment_state has shape"):
        train_iql(flat_config(IQLConfig, dataset=plain, out=tmp_path / "iql", steps=5, progress=False))


def test_baselines_run_closed_loop_on_collected_push_data(tmp_path: Path) -> None:
    from lmls.envs.sim_camera import SimCameraConfig
    from lmls.evaluation.config import EvalConfig
    from lmls.evaluation.rollout import evaluate
    from lmls.sources.collect import CollectConfig, collect

    data = tmp_path / "push"
    collect(CollectConfig(task="push", episodes=2, out=data, camera=SimCameraConfig(image_size=32), progress=False))
    ds = EpisodeDataset(data, stride=2)
    rewards = np.concatenate([event_rewards(ds, e, 0.05, 1.0, 2.0) for e in range(ds.num_episodes)])
    assert rewards.max() == 2.0 and (rewards == 1.0).any()  # the expert reaches the puck, then solves
    common = {"stride": 2, "views": 1, "candidates": 32, "progress": False, "cache_dir": tmp_path / "cache"}
    train_policy(
        flat_config(
            BCConfig, dataset=data, out=tmp_path / "bc", epochs=2, augment=AugmentConfig(input_size=32), **common
        )
    )
    train_iql(
        flat_config(
            IQLConfig,
            dataset=data,
            out=tmp_path / "iql",
            steps=20,
            batch_size=16,
            augment=AugmentConfig(input_size=32),
            **common,
        )
    )
    for method in ("bc", "iql"):
        result = evaluate(EvalConfig(checkpoint=tmp_path / method, episodes=1, max_steps=3, videos=0, progress=False))
        info = json.loads((result.out / "eval_info.json").read_text())
        assert result.controller == method and info["controller"] == method
        assert info["records"][0]["steps"] == 3 and result.out.name == f"eval-push-{method}"


def test_runs_whose_demonstrations_never_move_the_gripper_hold_it(tmp_path: Path) -> None:
    """Door-open and dial-turn keep the gripper closed throughout: G sees one class, and near 0.5 its decision
    would flip from image to image. The run records the state and every controller holds it."""
    from lmls.control.gripper_rule import GripperRule
    from lmls.control.lmls_planner import LMLSController
    from lmls.training.config import LMLSConfig

    closed = [sim_like_episode(14, k, reach_at=6, solved_at=11) for k in range(6)]
    for episode in closed:
        episode.gripper_labels = np.ones(14, np.int64)
    root = write_dataset(tmp_path / "closed", closed)
    images = [frame_pattern(k, 32, 32) for k in (3, 40, 77, 150, 333)]
    runs = {
        "bc": METHODS.get("bc").train(bc_config(root, tmp_path / "bc", epochs=1)),
        "iql": train_iql(iql_config(root, tmp_path / "iql", steps=10)),
        "lmls": METHODS.get("lmls").train(flat_config(LMLSConfig, **_settings(root, tmp_path / "lmls", epochs=1))),
    }
    for method, result in runs.items():
        saved = json.loads((result.checkpoint / "config.json").read_text())
        assert saved["gripper_constant"] == 1, method
        controller = load_controller(result.checkpoint)
        for image in images:
            action = controller.act(image, images[-1])
            assert action.gripper_close is True and action.info["gripper_probability"] == 1.0, method
        patient = load_controller(result.checkpoint, planner=PlannerConfig(gripper_patience=3, encoder="eager"))
        assert patient.act(images[0], images[-1]).gripper_close is True, method  # patience leaves a constant be
    assert isinstance(load_controller(runs["lmls"].checkpoint), LMLSController)

    # with both states among the labels, G decides: its probability is its own, strictly between 0 and 1
    mixed = METHODS.get("bc").train(bc_config(dataset_of_both(tmp_path), tmp_path / "bc-mixed", epochs=1))
    assert json.loads((mixed.checkpoint / "config.json").read_text())["gripper_constant"] is None
    probability = load_controller(mixed.checkpoint).act(images[0], images[-1]).info["gripper_probability"]
    assert 0.0 < probability < 1.0
    # where G decides, --gripper-patience holds the state until G has decided the other at that many steps
    patient = load_controller(mixed.checkpoint, planner=PlannerConfig(gripper_patience=2, encoder="eager"))
    said = iter([9.0, 9.0, 9.0, -9.0, 9.0, 9.0])
    patient.network.gripper_logits = lambda features: torch.tensor([next(said)])
    assert [patient.act(images[0], images[-1]).gripper_close for _ in range(4)] == [False, True, True, True]
    patient.reset(1)  # a new episode starts open and counts again
    assert [patient.act(images[0], images[-1]).gripper_close for _ in range(2)] == [False, True]
    # the state is read from every labelled training frame, not from G's subset of them
    rare = [sim_like_episode(14, k, reach_at=6, solved_at=11) for k in range(6)]
    for episode in rare:
        episode.gripper_labels = np.ones(14, np.int64)
        episode.gripper_labels[0] = 0  # one open frame per episode
    sampled = bc_config(write_dataset(tmp_path / "rare", rare), tmp_path / "bc-rare", epochs=1, gripper_frames=1)
    result = METHODS.get("bc").train(sampled)
    assert json.loads((result.checkpoint / "config.json").read_text())["gripper_constant"] is None
    # a checkpoint from before lmls recorded the rule keeps G's decision; one without labels leaves the gripper
    assert GripperRule.of({"gripper_trained": True}) == GripperRule(True, None)
    untrained = GripperRule.of({"gripper_trained": False, "gripper_constant": None})
    assert untrained.decide(lambda: torch.tensor([9.0]), 0.5, {}) is None
    held_open: dict = {}
    assert GripperRule(True, False).decide(lambda: torch.tensor([9.0]), 0.5, held_open) is False
    assert held_open == {"gripper_probability": 0.0}


def test_gripper_patience_changes_the_state_only_after_that_many_decisions_in_a_row() -> None:
    from lmls.control.gripper_rule import GripperPatience

    patience = GripperPatience(3)
    wanted = [True, True, False, True, True, True, True, False, False, False, True]
    assert [patience.update(w) for w in wanted] == [False] * 5 + [True] * 4 + [False] * 2
    assert patience.update(True) is False and patience.pending == 2  # two closes pending of three
    patience.reset()
    assert patience.closed is False and patience.pending == 0
    once = GripperPatience(1)
    assert [once.update(w) for w in wanted] == wanted  # 1: every decision obeyed at once, as without patience
    with pytest.raises(ConfigError, match="gripper_patience"):
        PlannerConfig(gripper_patience=0)


def dataset_of_both(tmp_path: Path) -> Path:
    return write_dataset(tmp_path / "both", [sim_like_episode(14, k, reach_at=6, solved_at=11) for k in range(6)])
