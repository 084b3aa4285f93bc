"""Controllers and evaluation: the planner's choices, its errors, closed-loop rollouts, statistics."""

from __future__ import annotations

import dataclasses
import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from lmls import geometry
from lmls.config_io import flat_config
from lmls.control.config import PlannerConfig
from lmls.control.controller import Controller
from lmls.control.lmls_planner import LMLSController
from lmls.control.loading import CONTROLLERS
from lmls.control.neighbour_planner import NeighbourController
from lmls.control.random_actions import RandomController
from lmls.data.config import AugmentConfig
from lmls.envs.sim_camera import SimCameraConfig
from lmls.errors import ConfigError, LmlsError
from lmls.evaluation.config import EvalConfig
from lmls.evaluation.rollout import evaluate
from lmls.evaluation.statistics import wilson_interval
from lmls.models.config import EncoderConfig
from lmls.sources.collect import CollectConfig, collect
from lmls.training.config import LMLSConfig, SamplerConfig
from lmls.training.trainer import train


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("control")
    collect(
        CollectConfig(task="push", episodes=2, out=root / "push", camera=SimCameraConfig(image_size=32), progress=False)
    )
    train(
        flat_config(
            LMLSConfig,
            dataset=root / "push",
            out=root / "run",
            epochs=2,
            batch_size=16,
            views=1,
            candidates=64,
            stride=2,
            progress=False,
            cache_dir=root / "cache",
            augment=AugmentConfig(input_size=32),
            sampler=SamplerConfig(negatives=16),
            encoder=EncoderConfig(embedding_dim=16),
        )
    )
    return root / "run"


def test_wilson_interval_known_values() -> None:
    assert wilson_interval(20, 20)[0] == pytest.approx(0.8389, abs=1e-4)
    assert wilson_interval(0, 20)[1] == pytest.approx(0.1611, abs=1e-4)
    low, high = wilson_interval(15, 80)
    assert (low, high) == (pytest.approx(0.11705, abs=1e-5), pytest.approx(0.28658, abs=1e-5))  # by hand
    assert wilson_interval(0, 0) == (0.0, 1.0)
    for trials in range(1, 301):  # the interval holds the rate exactly at 0 and at 1 (0/150 once gave 1.7e-18)
        assert wilson_interval(0, trials)[0] == 0.0 and wilson_interval(trials, trials)[1] == 1.0


def test_planner_picks_the_candidate_whose_prediction_is_closest(checkpoint: Path) -> None:
    controller = LMLSController.from_pretrained(checkpoint)
    assert isinstance(controller, Controller)
    rng = np.random.default_rng(0)
    image, goal = (rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in range(2))
    action = controller.act(image, goal)
    assert geometry.is_se3(action.motion) and action.gripper_close in (True, False) and not action.done
    embedding, _ = controller.encode(image)
    scores = controller.scores(embedding, controller.goal_embedding(goal))
    assert action.info["candidate"] == int(torch.argmin(scores))
    chosen = controller.candidates[action.info["candidate"]].numpy()
    np.testing.assert_allclose(action.motion[:3, 3], chosen, atol=1e-6)  # translation encoding, executed as is
    stopping = LMLSController.from_pretrained(checkpoint, PlannerConfig(stop_distance=2.0, candidates=8))
    assert stopping.act(image, goal).done and len(stopping.candidates) == 8


@pytest.mark.parametrize("cost", ["sum", "final"])
def test_multi_step_planner_rolls_sequences_through_dynamics(checkpoint: Path, cost: str) -> None:
    controller = LMLSController.from_pretrained(checkpoint, PlannerConfig(horizon=3, sequences=64, horizon_cost=cost))
    image, goal_image = (np.random.default_rng(k).integers(0, 255, (32, 32, 3), dtype=np.uint8) for k in (1, 2))
    embedding, _ = controller.encode(image)
    goal = controller.goal_embedding(goal_image)
    state = controller._rng.get_state()
    first, predicted = controller.plan(embedding, goal)
    # Redo the rollout by hand with the same sequences: pairwise F, three steps, the distance of every state.
    controller._rng.set_state(state)
    choices = torch.randint(0, len(controller.candidates), (64, 3), generator=controller._rng)
    z = embedding.expand(64, -1)
    distances = []
    with torch.no_grad():
        for step in range(3):
            z = controller.model.dynamics(z, controller.candidates[choices[:, step]])
            distances.append(-(z @ goal[0]))
    scores = torch.stack(distances).sum(0) if cost == "sum" else distances[-1]
    best = int(torch.argmin(scores))
    assert first == int(choices[best, 0])
    assert predicted == pytest.approx(float(distances[-1][best]), abs=1e-5)  # at the plan's end
    if cost == "sum":  # the two costs pick different sequences here, so the test tells them apart
        assert best != int(torch.argmin(distances[-1]))


def test_horizon_cost_is_sum_or_final() -> None:
    with pytest.raises(ConfigError, match="horizon_cost must be sum or final"):
        PlannerConfig(horizon=3, horizon_cost="mean")


def test_planner_holds_the_gripper_until_g_has_decided_at_patience_steps(checkpoint: Path) -> None:
    from lmls.control.gripper_rule import GripperRule

    rng = np.random.default_rng(1)
    images = [rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in range(8)]
    said_each_step = [9.0, 9.0, -9.0, 9.0, 9.0, 9.0, -9.0, -9.0]  # G: close twice, open, close three times

    def commands(patience: int) -> list[bool | None]:
        controller = LMLSController.from_pretrained(
            checkpoint, PlannerConfig(gripper_patience=patience, encoder="eager")
        )
        controller.gripper = GripperRule(True, None)  # G decides, whatever the two push demonstrations held
        said = iter(said_each_step)
        controller.model.gripper_logits = lambda features: torch.tensor([next(said)])
        controller.reset(0)
        return [controller.act(image, images[-1]).gripper_close for image in images]

    assert commands(1) == [True, True, False, True, True, True, False, False]
    assert commands(3) == [False] * 5 + [True] * 3  # closes at the third close in a row, then holds two opens


def test_planner_can_search_a_user_grid(checkpoint: Path) -> None:
    controller = LMLSController.from_pretrained(checkpoint, PlannerConfig(grid=5, grid_extent=0.01))
    assert controller.candidates.shape == (125, 3)
    assert float(controller.candidates.abs().max()) == pytest.approx(0.01)
    image = np.zeros((32, 32, 3), np.uint8)
    chosen = controller.act(image, image).motion[:3, 3]
    assert any(np.allclose(chosen, c, atol=1e-7) for c in controller.candidates.numpy())


def test_optimised_encoder_matches_the_model(checkpoint: Path) -> None:
    fast = LMLSController.from_pretrained(checkpoint)
    plain = LMLSController.from_pretrained(checkpoint, PlannerConfig(encoder="eager"))
    image = np.random.default_rng(4).integers(0, 255, (32, 32, 3), dtype=np.uint8)
    torch.testing.assert_close(fast.encode(image)[0], plain.encode(image)[0], atol=1e-4, rtol=1e-4)
    assert fast.act(image, image).info["candidate"] == plain.act(image, image).info["candidate"]


@pytest.mark.slow  # inductor compiles the quantized trunk
def test_the_int8_controller_calibrates_on_its_training_frames_and_its_trunk_agrees_with_fp32(checkpoint: Path) -> None:
    """Trunk features on frames of the kind it was calibrated for (wrist views of the task; uniform noise would be
    clipped). The embedding's agreement depends on the head's standardisation, which can magnify the error of a
    feature of small spread: bench_encoder_decisions.py measures what matters, the planner's choices."""
    from lmls.data.dataset import EpisodeDataset

    fast = LMLSController.from_pretrained(checkpoint, PlannerConfig(encoder="int8"))
    plain = LMLSController.from_pretrained(checkpoint, PlannerConfig(encoder="eager"))
    with EpisodeDataset(checkpoint.parent / "push", progress=False) as ds:
        images = [ds.image(e, t) for e in range(ds.num_episodes) for t in (1, ds.episode_length(e) // 2)]
    features = [(fast.encode(image)[1][0], plain.encode(image)[1][0]) for image in images]
    cosines = [float(torch.nn.functional.cosine_similarity(a, b, dim=0)) for a, b in features]
    assert min(cosines) > 0.99 and not all(torch.equal(a, b) for a, b in features), cosines


def test_the_int8_controller_says_when_its_calibration_dataset_is_missing(checkpoint: Path, tmp_path: Path) -> None:
    moved = tmp_path / "run"
    shutil.copytree(checkpoint, moved)
    saved = json.loads((moved / "checkpoints/last/config.json").read_text())
    saved["config"]["run"]["dataset"] = str(tmp_path / "gone")
    (moved / "checkpoints/last/config.json").write_text(json.dumps(saved))
    with pytest.raises(
        ConfigError, match=r"gone .field config.run.dataset. is not an lmls dataset here; --encoder int8 calibrates"
    ):
        LMLSController.from_pretrained(moved, PlannerConfig(encoder="int8"))


def test_planner_refuses_wrong_images(checkpoint: Path) -> None:
    controller = LMLSController.from_pretrained(checkpoint)
    image = np.zeros((32, 32, 3), np.uint8)
    with pytest.raises(LmlsError, match="goal_image has shape"):
        controller.act(image, np.zeros((16, 16, 3), np.uint8))
    with pytest.raises(LmlsError, match="trained on"):
        controller.act(np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64, 3), np.uint8))
    with pytest.raises(LmlsError, match="uint8"):
        controller.act(image.astype(np.float32), image)


def test_random_controller_uses_the_checkpoint_candidates(checkpoint: Path) -> None:
    controller = RandomController.from_pretrained(checkpoint, seed=3)
    image = np.zeros((32, 32, 3), np.uint8)
    picks = {controller.act(image, image).info["candidate"] for _ in range(20)}
    assert len(picks) > 5 and CONTROLLERS.names() == ["lmls", "bc", "ibc", "iql", "neighbours", "random"]


def test_distance_only_planner_scores_recorded_next_states_without_dynamics(checkpoint: Path, monkeypatch) -> None:
    from lmls.data.dataset import EpisodeDataset
    from lmls.data.transitions import split_episodes

    controller = NeighbourController.from_pretrained(checkpoint, PlannerConfig(neighbours=4))
    memory = controller.memory
    with EpisodeDataset(checkpoint.parent / "push", stride=2) as ds:  # the fixture's dataset
        (episode,), _ = split_episodes(ds.num_episodes, 0.1, 0)  # the run's one training episode
        assert len(memory) == ds.episode_length(int(episode)) - 1  # every training transition, nothing else
        assert torch.allclose(memory.actions, torch.from_numpy(ds.actions(int(episode))).float())
        image, after, goal = ds.image(int(episode), 0), ds.image(int(episode), 1), ds.goal_image(1 - int(episode))
    with torch.no_grad():
        embedding = controller.model.head(controller.images(image))[0]
        goal_embedding = controller.model.head(controller.images(goal))[0]
        after_embedding = controller.model.head(controller.images(after))[0]
    # the memory's embeddings (from the trunk feature cache) are what the controller sees at run time
    assert torch.allclose(memory.now[0], embedding, atol=1e-4) and torch.allclose(
        memory.after[0], after_embedding, atol=1e-4
    )

    def no_dynamics(*args: object, **kwargs: object) -> None:
        raise AssertionError("the distance-only planner called F")

    monkeypatch.setattr(controller.model.dynamics, "forward", no_dynamics)
    monkeypatch.setattr(controller.model.dynamics, "forward_features", no_dynamics)
    action = controller.act(image, goal)
    near = torch.topk(memory.now @ embedding, 4).indices
    expected = int(near[torch.argmin(-(memory.after[near] @ goal_embedding))])  # by brute force
    assert action.info["candidate"] == expected
    assert action.info["predicted_distance"] == pytest.approx(float(-(memory.after[expected] @ goal_embedding)))
    motion = geometry.decode_action(memory.actions[expected].numpy().astype(np.float64), controller.encoding)
    assert np.allclose(action.motion, motion)


def test_offline_planner_benchmark_scores_the_held_out_episode(checkpoint: Path) -> None:
    import importlib.util

    from lmls.data.dataset import EpisodeDataset
    from lmls.data.transitions import split_episodes
    from lmls.evaluation.held_out import held_out_report

    path = Path(__file__).parents[1] / "benchmarks" / "bench_planner_offline.py"
    spec = importlib.util.spec_from_file_location("bench_planner_offline", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)  # the benchmark imports and names what it reports
    assert bench.held_out_report is held_out_report
    row = held_out_report(checkpoint)
    controller = LMLSController.from_pretrained(checkpoint)
    with EpisodeDataset(checkpoint.parent / "push", stride=2) as ds:
        _, (episode,) = split_episodes(ds.num_episodes, 0.1, 0)  # the run's one held-out episode
        frames = [ds.image(int(episode), t) for t in range(ds.episode_length(int(episode)))]
        actions = torch.from_numpy(ds.actions(int(episode))).float()
        labels = ds.gripper_labels(int(episode))[:-1]  # at each transition's first frame
    with torch.no_grad():
        embedded = torch.cat([controller.model.head(controller.images(frame)) for frame in frames])
        predicted = controller.model.dynamics(embedded[:-1], actions)
    cos = torch.nn.functional.cosine_similarity
    assert row["held_out_episodes"] == 1 and row["transitions"] == len(frames) - 1
    assert row["next_cos"] == pytest.approx(float(cos(embedded[:-1], embedded[1:], dim=1).mean()), abs=1e-4)
    assert row["predicted_next_cos"] == pytest.approx(float(cos(predicted, embedded[1:], dim=1).mean()), abs=1e-4)
    assert 0 <= row["demo_rank_mean"] < 1 and row["cos_to_goal"][-1] == 1.0
    curve = np.append((embedded[:-1] @ embedded[-1]).numpy(), 1.0)  # cos(i_t, i_g) with the last frame the goal
    assert row["bumps"] == [pytest.approx(float(np.max(np.maximum.accumulate(curve) - curve)), abs=1e-3)]
    assert row["cos_rises"] == pytest.approx(float(np.mean(np.diff(curve) > 0)))
    counts = {"open": int((labels == 0).sum()), "closed": int((labels == 1).sum())}
    phases = row["translation_agreement_by_phase"]
    assert {name: group["transitions"] for name, group in phases.items()} == {k: n for k, n in counts.items() if n}
    unit = torch.nn.functional.normalize
    chance = float((unit(actions[:, :3], dim=1) @ unit(controller.candidates[:, :3], dim=1).T).mean())
    assert row["translation_agreement_chance"] == pytest.approx(chance, abs=1e-5)
    rollout = row["rollout"]  # F composed along the demonstrated actions, recomputed here by plain loops
    assert rollout["1"]["predicted_cos"] == pytest.approx(row["predicted_next_cos"], abs=1e-4)
    with torch.no_grad():
        for k in (2, 3):
            windows = len(frames) - k
            twice = []
            for t in range(windows):
                state = embedded[t : t + 1]
                for step in range(k):
                    state = controller.model.dynamics(state, actions[t + step : t + step + 1])
                twice.append(float(state[0] @ embedded[t + k]))
            assert rollout[str(k)]["windows"] == windows
            assert rollout[str(k)]["predicted_cos"] == pytest.approx(float(np.mean(twice)), abs=1e-4)
            current = float(np.mean([float(embedded[t] @ embedded[t + k]) for t in range(windows)]))
            assert rollout[str(k)]["current_cos"] == pytest.approx(current, abs=1e-4)
            assert 0 <= rollout[str(k)]["sequence_rank"] <= 1
            assert all(-1 <= v <= 1 for v in rollout[str(k)]["plan_agreement"].values())
    one = rollout["1"]["plan_agreement"]
    assert one["sum"] == one["final"]  # one step: the two costs are the same


def test_distance_only_planner_names_a_missing_dataset(checkpoint: Path, tmp_path: Path) -> None:
    import shutil

    moved = tmp_path / "checkpoint"
    shutil.copytree(checkpoint / "checkpoints" / "last", moved)
    saved = json.loads((moved / "config.json").read_text())
    saved["config"]["run"]["dataset"] = str(tmp_path / "gone")
    (moved / "config.json").write_text(json.dumps(saved))
    with pytest.raises(ConfigError, match="gone .field config.run.dataset. is not an lmls dataset here"):
        NeighbourController.from_pretrained(moved)
    with pytest.raises(ConfigError, match="neighbours must be >= 1"):
        PlannerConfig(neighbours=0)


def test_eval_writes_records_ci_and_videos(checkpoint: Path, tmp_path: Path) -> None:
    result = evaluate(
        EvalConfig(checkpoint=checkpoint, episodes=2, max_steps=4, videos=1, out=tmp_path / "eval", progress=False)
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["episodes"] == 2 and len(info["records"]) == 2
    assert info["ci95"] == list(wilson_interval(info["successes"], 2))
    assert {"seed", "success_end", "success_any", "steps", "final_distance", "goal"} <= set(info["records"][0])
    assert info["split"] == "val" and info["seeds"]["base_seed"] == 1000 and info["goal"] == "independent"
    assert info["successes"] == sum(r["success_end"] for r in info["records"])
    assert info["successes_any"] == sum(r["success_any"] for r in info["records"])
    assert info["records"][0]["seed"] != info["records"][1]["seed"]
    assert (tmp_path / "eval" / "rollout-000.mp4").stat().st_size > 0
    assert info["task_revision"] == 0 and info["revision_mismatch"] is None  # push's data and goals: revision 0
    assert not (tmp_path / "eval" / "rollout-001.mp4").exists()
    assert result.episodes == 2
    again = evaluate(
        EvalConfig(checkpoint=checkpoint, episodes=2, max_steps=4, videos=0, out=tmp_path / "again", progress=False)
    )
    assert [r["seed"] for r in json.loads((tmp_path / "again" / "eval_info.json").read_text())["records"]] == [
        r["seed"] for r in info["records"]
    ]  # identical starts: comparisons are paired
    assert again.episodes == 2


def test_eval_names_a_checkpoint_trained_on_older_experts() -> None:
    from lmls.evaluation.rollout import revision_mismatch

    source = {"kind": "metaworld", "task": "obstacle-push"}
    message = revision_mismatch(Path("runs/old"), source | {"expert_revision": 0}, "obstacle-push")
    assert message is not None and "runs/old" in message and "revision 0" in message and "revision 1" in message
    assert "lmls collect --task obstacle-push" in message
    assert revision_mismatch(Path("runs/new"), source | {"expert_revision": 1}, "obstacle-push") is None
    unknown = revision_mismatch(Path("runs/unknown"), source, "obstacle-push")  # collected before it was recorded
    assert unknown is not None and "does not record" in unknown and "revision 1" in unknown
    assert revision_mismatch(Path("runs/push"), {"task": "push"}, "push") is None  # push was never revised
    assert revision_mismatch(Path("runs/push"), {"task": "push"}, "obstacle-push") is None  # another task's data


def test_eval_trace_records_every_step(checkpoint: Path, tmp_path: Path) -> None:
    config = EvalConfig(checkpoint=checkpoint, episodes=1, max_steps=3, videos=0, progress=False, trace=True)
    evaluate(dataclasses.replace(config, out=tmp_path / "eval"))
    record = json.loads((tmp_path / "eval" / "eval_info.json").read_text())["records"][0]
    trace = record["trace"]
    assert [t["step"] for t in trace] == list(range(1, record["steps"] + 1))
    assert {"distance", "predicted_distance", "candidate", "gripper_close", "object_after"} <= set(trace[0])
    candidates = LMLSController.from_pretrained(checkpoint).candidates.numpy()
    for t in trace:  # the motion executed is the candidate chosen (translation encoding)
        np.testing.assert_allclose(t["motion_m"], candidates[int(t["candidate"])], atol=1e-5)
    for before, after in itertools.pairwise(trace):  # consecutive steps continue where the last ended
        assert after["hand_before"] == before["hand_after"]
    assert trace[-1]["hand_after"] != trace[0]["hand_before"]  # the hand moved
    evaluate(dataclasses.replace(config, out=tmp_path / "plain", trace=False))
    assert "trace" not in json.loads((tmp_path / "plain" / "eval_info.json").read_text())["records"][0]


@pytest.fixture(scope="module")
def traced_eval(checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One evaluation (3 episodes over 2 workers, traced, 2 videos, the first 2 episodes in a Rerun view) that the
    LeRobot-keys and Rerun tests both read: eval_info.json and rollouts.rrd in the returned folder's parent."""
    root = tmp_path_factory.mktemp("traced")
    config = EvalConfig(checkpoint=checkpoint, episodes=3, max_steps=4, videos=2, progress=False, trace=True)
    evaluate(dataclasses.replace(config, out=root / "eval", rerun=root / "rollouts.rrd", rerun_episodes=2, workers=2))
    return root / "eval"


def test_eval_info_carries_lerobots_keys_read_as_lerobot_reads_them(traced_eval: Path) -> None:
    info = json.loads((traced_eval / "eval_info.json").read_text())
    records = info["records"]
    for record, episode in zip(records, info["per_episode"], strict=True):  # lerobot-eval's per-episode keys
        rewards = [t["reward"] for t in record["trace"]]  # each controller step's Meta-World reward
        assert episode == {
            "episode_ix": record["episode"],
            "sum_reward": pytest.approx(sum(rewards)),
            "max_reward": max(rewards),
            "success": record["success_any"],  # LeRobot's success: solved at some step
            "seed": record["seed"],
        }
        assert record["sum_reward"] == episode["sum_reward"] and len(rewards) == record["steps"]
    aggregated = info["aggregated"]
    assert aggregated["pc_success"] == pytest.approx(100 * info["successes_any"] / 3)
    assert aggregated["n_episodes"] == 3 and aggregated["n_success"] == info["successes_any"]
    low, high = wilson_interval(info["successes_any"], 3)
    assert aggregated["pc_success_ci95"] == pytest.approx([100 * low, 100 * high])
    assert aggregated["avg_sum_reward"] == pytest.approx(np.mean([e["sum_reward"] for e in info["per_episode"]]))
    assert aggregated["avg_max_reward"] == pytest.approx(np.mean([e["max_reward"] for e in info["per_episode"]]))
    assert 0 < aggregated["eval_ep_s"] == pytest.approx(aggregated["eval_s"] / 3)
    assert info["video_paths"] == [str(traced_eval / f"rollout-00{k}.mp4") for k in range(2)]
    assert all(Path(p).stat().st_size > 0 for p in info["video_paths"])  # the paths hold the videos, once moved


def test_eval_rerun_logs_each_rollouts_choice_and_its_outcome(traced_eval: Path) -> None:
    from test_rerun_views import read_rrd

    rrd = traced_eval.parent / "rollouts.rrd"
    info = json.loads((traced_eval / "eval_info.json").read_text())
    assert info["rerun"] == str(rrd) and not (traced_eval / ".rerun-episodes").exists()
    entities = read_rrd(rrd)
    assert {p.split("/")[1] for p in entities if p.startswith("/episode_")} == {"episode_000", "episode_001"}
    for record in info["records"][:2]:
        name, trace = f"episode_{record['episode']:03d}", record["trace"]
        scalars = {
            key: np.array(entities[f"/{name}/{key}"]["Scalars:scalars"])[:, 0]
            for key in ("distance", "gripper_probability", "gripper_close", "sim/reward", "sim/obj_to_target")
        }
        np.testing.assert_allclose(scalars["distance"], [t["distance"] for t in trace], rtol=1e-6)
        np.testing.assert_allclose(scalars["gripper_probability"], [t["gripper_probability"] for t in trace], rtol=1e-6)
        np.testing.assert_array_equal(scalars["gripper_close"], [float(t["gripper_close"]) for t in trace])
        np.testing.assert_allclose(scalars["sim/reward"], [t["reward"] for t in trace], rtol=1e-6)
        assert scalars["sim/obj_to_target"][-1] == pytest.approx(record["final_info"]["obj_to_target"], rel=1e-6)
        candidates = entities[f"/world/{name}/camera/candidates"]
        distances = [np.asarray(v) for v in candidates["distances"]]
        assert all(len(d) == 64 for d in distances) and len(distances) == record["steps"]
        assert [int(np.argmin(d)) for d in distances] == [t["candidate"] for t in trace]  # the planner's pick
        camera = entities[f"/world/{name}/camera"]
        rotations = np.array(camera["Transform3D:mat3x3"])[:, 0].reshape(-1, 3, 3).transpose(0, 2, 1)
        arrows = np.array(entities[f"/world/{name}/action"]["Arrows3D:vectors"])[:, 0]
        motions = np.array([t["motion_m"] for t in trace])
        np.testing.assert_allclose(arrows, np.einsum("kij,kj->ki", rotations, motions), atol=2e-5)
        assert len(entities[f"/{name}/goal"]["EncodedImage:blob"]) == 1


def test_camera_motion_becomes_the_hand_command() -> None:
    from lmls.envs.metaworld_tasks import SimTask

    with SimTask("push", SimCameraConfig(image_size=32)) as task:
        task.reset(0)
        pose = task.camera_pose()
        world_step = np.array([0.004, -0.002, 0.003])
        motion = geometry.make_transform(np.eye(3), pose[:3, :3].T @ world_step)  # camera-frame translation
        command = task.command_for_motion(motion, gripper_close=True)
        np.testing.assert_allclose(command[:3], world_step / 0.01, atol=1e-9)
        assert command[3] == 1.0


def test_demo_runs_end_to_end_and_reports(tmp_path: Path) -> None:
    from lmls.evaluation.demo import DemoConfig, run_demo

    tiny = DemoConfig(
        out=tmp_path / "demo",
        demos=2,
        image_size=32,
        epochs=1,
        episodes=1,
        max_steps=3,
        workers=1,
        progress=False,
    )
    report = run_demo(tiny)
    text = report.read_text()
    assert "| lmls | " in text and "| random | " in text and "95% CI" in text
    assert "slides onto the puck" in text  # the default demonstrator, push-correct's expert, is named
    assert "pitched 15 degrees forward" in text
    saved = json.loads((tmp_path / "demo" / "push-correct-demos" / "meta" / "lmls_config.json").read_text())
    assert saved["config"]["camera"]["tilt"] == 15.0
    assert (tmp_path / "demo" / "push-correct-demos" / "meta" / "info.json").is_file()
    assert (tmp_path / "demo" / "losses.png").is_file()
    assert (tmp_path / "demo" / "run" / "eval-push-correct-lmls" / "rollout-000.mp4").is_file()
    timings = json.loads((tmp_path / "demo" / "timings.json").read_text())
    stages = timings["stages"]
    assert set(stages) == {"collect", "train", "train epochs", "evaluate lmls", "evaluate random"}
    assert (
        0 < stages["train epochs"] < stages["train"]
        and sum(stages.values()) - stages["train epochs"] <= timings["seconds"]
    )
    assert "trunk features and start-up" in text and timings["machine"]["cpus"]
    data = tmp_path / "demo" / "push-correct-demos" / "meta" / "info.json"
    collected = data.stat().st_mtime_ns
    evaluated = [(tmp_path / "demo" / "run" / f"eval-push-correct-{m}" / "eval_info.json") for m in ("lmls", "random")]
    stamps = [e.stat().st_mtime_ns for e in evaluated]
    rerun = run_demo(tiny)  # resumes: nothing is collected, trained or evaluated again
    assert "Final validation metrics: {'val/" in rerun.read_text() and data.stat().st_mtime_ns == collected
    assert json.loads((tmp_path / "demo" / "timings.json").read_text())["stages"]["train epochs"] == 0.0
    assert [e.stat().st_mtime_ns for e in evaluated] == stamps
    assert "and 4 augmented views of each frame" in rerun.read_text()
    fewer = run_demo(dataclasses.replace(tiny, views=1))  # other training settings: trained and evaluated again
    assert "and 1 augmented view of each frame" in fewer.read_text() and data.stat().st_mtime_ns == collected
    assert json.loads((tmp_path / "demo" / "timings.json").read_text())["stages"]["train epochs"] > 0
    saved_run = json.loads((tmp_path / "demo" / "run" / "config.json").read_text())["config"]
    assert saved_run["run"]["views"] == 1
    assert all(e.stat().st_mtime_ns != stamp for e, stamp in zip(evaluated, stamps, strict=True))
    other = run_demo(dataclasses.replace(tiny, tilt=0.0))  # other settings: collected and trained again
    saved = json.loads((tmp_path / "demo" / "push-correct-demos" / "meta" / "lmls_config.json").read_text())
    assert saved["config"]["camera"]["tilt"] == 0.0 and "pitched 0 degrees forward" in other.read_text()
    trained_on = json.loads((tmp_path / "demo" / "run" / "checkpoints" / "last" / "config.json").read_text())
    assert trained_on["model"]["source"]["camera"]["tilt"] == 0.0  # the model was trained on the new data


def test_a_checkpoint_whose_config_does_not_match_its_weights_is_refused(checkpoint: Path, tmp_path: Path) -> None:
    import shutil

    from lmls.models.checkpoint import load_checkpoint

    copy = tmp_path / "ckpt"
    shutil.copytree(checkpoint / "checkpoints" / "last", copy)
    config = json.loads((copy / "config.json").read_text())
    config["model"]["action_dim"] = 12
    (copy / "config.json").write_text(json.dumps(config))
    with pytest.raises(LmlsError, match="does not match its config.json"):
        load_checkpoint(copy)
    with pytest.raises(LmlsError, match="no checkpoint here"):
        load_checkpoint(tmp_path / "nothing")
    for workers in (1, 2):  # lmls eval says so in one line and leaves no output folder behind
        out = tmp_path / f"eval-{workers}"
        with pytest.raises(LmlsError, match="does not match its config.json"):
            evaluate(EvalConfig(checkpoint=copy, episodes=2, max_steps=2, videos=1, workers=workers, out=out))
        assert not out.exists() and not list(tmp_path.glob(f".eval-{workers}*"))
    del config["model"]
    (copy / "config.json").write_text(json.dumps(config))
    with pytest.raises(LmlsError, match=r"ckpt/config.json: has no 'model' object"):
        evaluate(EvalConfig(checkpoint=copy, episodes=1, max_steps=1, out=tmp_path / "eval-no-model"))
    (copy / "config.json").write_text("{not json")
    with pytest.raises(LmlsError, match=r"ckpt/config.json: not valid JSON"):
        evaluate(EvalConfig(checkpoint=copy, episodes=1, max_steps=1, out=tmp_path / "eval-no-json"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]


def test_oracle_gripper_takes_the_experts_gripper_command() -> None:
    from lmls.control.controller import Action
    from lmls.envs.metaworld_tasks import SimTask
    from lmls.evaluation.rollout import Execution, run_episode

    class FollowsTheExpertButNeverCloses:
        def reset(self, seed: int | None = None) -> None:
            pass

        def act(self, image: np.ndarray, goal_image: np.ndarray) -> Action:
            world = task.expert_action()[:3] * task.env.action_scale
            motion = geometry.make_transform(np.eye(3), task.camera_pose()[:3, :3].T @ world)
            return Action(motion=motion, gripper_close=False, done=False, info={})

    with SimTask("push", SimCameraConfig(image_size=32)) as task:
        sent: list[tuple[float, float]] = []
        original = task.step

        def step(command: np.ndarray, render: bool = True):
            if render:  # the controller's steps (expert_goal runs the expert without rendering)
                sent.append((float(command[3]), float(task.expert_action()[3])))
            return original(command, render)

        task.step = step  # type: ignore[method-assign]
        run_episode(task, FollowsTheExpertButNeverCloses(), 3, 60, execution=Execution("command", oracle_gripper=True))
        assert [s for s, _ in sent] == [1.0 if e > 0 else -1.0 for _, e in sent]
        assert any(e > 0 for _, e in sent)  # the expert closed at some point, so the override mattered
        sent.clear()
        run_episode(task, FollowsTheExpertButNeverCloses(), 3, 10, execution=Execution("command"))
        assert all(s == -1.0 for s, _ in sent)


def test_a_blocking_grasp_closes_the_fingers_with_the_hand_held_still() -> None:
    from lmls.control.controller import Action
    from lmls.envs.metaworld_tasks import SimTask
    from lmls.evaluation.rollout import Execution, run_episode

    class ClosesWithoutMoving:
        def reset(self, seed: int | None = None) -> None:
            pass

        def act(self, image: np.ndarray, goal_image: np.ndarray) -> Action:
            return Action(motion=np.eye(4), gripper_close=True, done=False, info={})

    with SimTask("push", SimCameraConfig(image_size=32)) as task:
        record = run_episode(task, ClosesWithoutMoving(), 3, 1, execution=Execution(gripper_steps=10))
        assert record["sim_steps"] >= 10  # the grasp's steps, then the (zero) motion's
        task.reset(3)
        hand = task.env.data.body("hand").xpos.copy()
        step, count = task.actuate_gripper(True, 10)
        assert count == 10 and step.state[3] < 0.9  # the fingers closed (1 = open) ...
        assert np.linalg.norm(task.env.data.body("hand").xpos - hand) < 0.005  # ... and the hand stayed put
        no_wait = run_episode(task, ClosesWithoutMoving(), 3, 1, execution=Execution())
        assert no_wait["sim_steps"] < record["sim_steps"]


def test_parallel_evaluation_equals_the_serial_run(checkpoint: Path, tmp_path: Path) -> None:
    def run(workers: int, out: str) -> list[dict]:
        evaluate(
            EvalConfig(
                checkpoint=checkpoint,
                episodes=3,
                max_steps=5,
                videos=1,
                workers=workers,
                out=tmp_path / out,
                progress=False,
                planner=PlannerConfig(horizon=2, sequences=32),  # random sequences: needs per-episode seeding
            )
        )
        records = json.loads((tmp_path / out / "eval_info.json").read_text())["records"]
        return [{k: v for k, v in r.items() if k != "seconds"} for r in records]

    serial, parallel = run(1, "serial"), run(2, "parallel")
    assert [r["episode"] for r in parallel] == [0, 1, 2]
    assert parallel == serial
    assert (tmp_path / "parallel" / "rollout-000.mp4").stat().st_size > 0


def test_servo_executes_an_action_that_one_command_cuts_short() -> None:
    from lmls.envs.metaworld_tasks import SimTask

    errors = {}
    with SimTask("push", SimCameraConfig(image_size=32)) as task:
        for name in ("servo", "command"):
            task.reset(0)
            pose = task.camera_pose()
            world_step = np.array([0.012, 0.006, 0.0])  # within one command's 1 cm per axis
            motion = geometry.make_transform(np.eye(3), pose[:3, :3].T @ world_step)
            if name == "servo":
                step, count = task.move_camera(motion, gripper_close=False, substeps=8)
                assert 1 <= count <= 8 and step.image.shape == (32, 32, 3)
            else:
                step = task.step(task.command_for_motion(motion, gripper_close=False))
            errors[name] = float(np.linalg.norm(step.camera_pose[:3, 3] - (pose[:3, 3] + world_step)))
    # the hand's lag leaves most of one command undone; the servo gets most of the way
    assert errors["servo"] < 0.5 * errors["command"] and errors["servo"] < 0.007, errors


def test_planner_falls_back_to_the_eager_trunk_when_tracing_cannot_pool(tmp_path: Path) -> None:
    from lmls.models.encoder import Trunk
    from lmls.models.lmls_model import LMLSModel

    model = LMLSModel(Trunk(pool_grid=4), 16, 3).eval()  # 224 px -> a 7 x 7 map, which 4 does not divide
    info = {"encoding": "translation", "input_size": 224, "image_shape": [224, 224, 3], "median_step_m": 0.01}
    controller = LMLSController(model, torch.randn(8, 3) * 0.01, info, PlannerConfig())
    image = np.zeros((224, 224, 3), np.uint8)
    action = controller.act(image, image)
    assert action.motion.shape == (4, 4) and controller.images.trunk is model.trunk


def test_the_planners_stop_test_ends_each_episode_where_its_traces_say(checkpoint: Path, tmp_path: Path) -> None:
    """The LMLS planner restarts its stop test every episode, so a stopped evaluation is the free one cut where
    lmls stop-rule says it would be."""
    from lmls.control.stop_test import StopTest
    from lmls.evaluation.stop_rule import outcome_with_stop

    config = EvalConfig(checkpoint=checkpoint, episodes=3, max_steps=10, videos=0, progress=False)
    evaluate(dataclasses.replace(config, out=tmp_path / "free"))
    free = json.loads((tmp_path / "free" / "eval_info.json").read_text())["records"]
    test = StopTest(patience=2)
    stopped_config = dataclasses.replace(config, out=tmp_path / "stopped", planner=PlannerConfig(stop_patience=2))
    evaluate(stopped_config)
    stopped = json.loads((tmp_path / "stopped" / "eval_info.json").read_text())["records"]
    assert [outcome_with_stop(r, test) for r in free] == [(r["success_end"], r["steps"]) for r in stopped]
    assert all(r["stopped_by_controller"] for r in stopped) and all(r["steps"] < 10 for r in stopped)


def test_eval_agreement_compares_every_step_with_the_expert(checkpoint: Path, tmp_path: Path) -> None:
    config = EvalConfig(checkpoint=checkpoint, episodes=2, max_steps=5, videos=0, progress=False, agreement=True)
    evaluate(dataclasses.replace(config, out=tmp_path / "eval"))
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert all(len(r["agreement"]) == r["steps"] for r in info["records"])  # the planner never stops here
    summary = info["agreement"]
    assert sum(s["steps"] for s in summary.values()) == sum(r["steps"] for r in info["records"])
    assert all(0.0 <= s["mean_angle_deg"] <= 180.0 for s in summary.values() if s["steps_with_angle"])


def test_eval_oracle_distance_runs_and_is_recorded(checkpoint: Path, tmp_path: Path) -> None:
    config = EvalConfig(checkpoint=checkpoint, episodes=1, max_steps=3, videos=0, progress=False, oracle_distance=4)
    evaluate(dataclasses.replace(config, out=tmp_path / "oracle", trace=True))
    info = json.loads((tmp_path / "oracle" / "eval_info.json").read_text())
    assert info["oracle_distance"] == 4 and info["records"][0]["steps"] == 3
    with pytest.raises(ConfigError, match="oracle_distance and true_dynamics must be >= 0"):
        EvalConfig(checkpoint=checkpoint, oracle_distance=-1)


def test_eval_true_dynamics_scores_reached_images_and_records_how_f_ranks_them(
    checkpoint: Path, tmp_path: Path
) -> None:
    controller = LMLSController.from_pretrained(checkpoint)
    rng = np.random.default_rng(1)
    images, goal = rng.integers(0, 255, (3, 32, 32, 3), dtype=np.uint8), rng.integers(0, 255, (32, 32, 3), np.uint8)
    one_by_one = [float(-(controller.encode(image)[0][0] @ controller.goal_embedding(goal)[0])) for image in images]
    np.testing.assert_allclose(controller.image_distances(images, goal), one_by_one, atol=1e-5)  # batched = single
    config = EvalConfig(checkpoint=checkpoint, episodes=2, max_steps=3, videos=0, progress=False, true_dynamics=4)
    evaluate(dataclasses.replace(config, out=tmp_path / "true"))
    info = json.loads((tmp_path / "true" / "eval_info.json").read_text())
    assert info["true_dynamics"] == 4 and info["oracle_distance"] == 0
    rows = [row for r in info["records"] for row in r["true_dynamics"]]
    assert len(rows) == sum(r["steps"] for r in info["records"]) == 6
    overall = info["true_dynamics_fit"]["overall"]
    assert overall["steps"] == 6 and overall["regret"] >= 0.0 and 0.0 <= overall["picks_best"] <= 1.0
    assert all(row[1] is None or -1.0 <= row[1] <= 1.0 for row in rows)
    assert sum(v["steps"] for k, v in info["true_dynamics_fit"].items() if k != "overall") == 6
    with pytest.raises(ConfigError, match="use one"):
        EvalConfig(checkpoint=checkpoint, oracle_distance=4, true_dynamics=4)


def test_eval_held_out_reports_the_runs_held_out_demonstrations(checkpoint: Path, tmp_path: Path, capsys) -> None:
    from lmls.cli import main

    out = tmp_path / "eval"
    argv = ["eval", str(checkpoint), "--episodes", "1", "--max-steps", "2", "--videos", "0", "--held-out"]
    assert main([*argv, "--out", str(out), "--no-progress"]) in (0, None)
    row = json.loads((out / "eval_info.json").read_text())["held_out"]
    assert row["held_out_episodes"] == 1 and len(row["bumps"]) == 1 and row["bump_mean"] >= 0
    printed = capsys.readouterr().out
    assert "held-out demonstrations (1): cos(i_t, i_g) rises at" in printed
    assert f"1 steps {row['rollout']['1']['predicted_cos']:.2f} (i_t's" in printed
