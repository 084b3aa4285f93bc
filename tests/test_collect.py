"""Simulated demonstrations: a small real Meta-World collection and the camera options."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from lmls import geometry
from lmls.config_io import config_to_dict
from lmls.data.dataset import EpisodeDataset
from lmls.data.inspect import digest
from lmls.envs import metaworld_tasks
from lmls.envs.metaworld_tasks import METAWORLD_V3, TASKS, SimTask, make_sim_task
from lmls.envs.sim_camera import SimCameraConfig, TableTexture
from lmls.envs.starts import episode_seed
from lmls.errors import ConfigError, SourceError, UnknownNameError
from lmls.sources.collect import CollectConfig, collect, record_episode


def push_config(out: Path) -> CollectConfig:
    return CollectConfig(
        task="push", episodes=2, out=out, seed=3, camera=SimCameraConfig(image_size=64), progress=False
    )


@pytest.fixture(scope="module")
def push_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("collect") / "push"
    return out, collect(push_config(out))


def test_collect_writes_successful_episodes_with_poses(push_dataset: tuple[Path, object]) -> None:
    out, result = push_dataset
    assert result.kept == 2
    ds = EpisodeDataset(out)
    assert ds.num_episodes == 2 and ds.image_shape == (64, 64, 3)
    assert ds.fps == 80
    for episode in range(2):
        assert ds.success(episode) is True
        assert ds.feature(episode, "next.success")[-1]
        # The wrist camera tracks the hand with a fixed orientation: it translates as the hand does.
        poses = ds.camera_poses(episode)
        hand = ds.feature(episode, "observation.environment_state")[:, :3]
        np.testing.assert_allclose(poses[:, :3, 3] - poses[0, :3, 3], hand - hand[0], atol=2e-3)
        np.testing.assert_allclose(geometry.rotation_angle(ds.motions(episode)), 0.0, atol=1e-3)
        # OpenCV convention: the camera looks down at the table (its +z axis points to world -z).
        assert poses[0, 2, 2] < -0.9
        labels = ds.gripper_labels(episode)
        assert set(np.unique(labels)) <= {0, 1} and labels[-1] == 1  # push grasps the puck
        assert ds.goal_image(episode).shape == (64, 64, 3)
    assert (out / "meta" / "lmls_config.json").is_file()


def test_collecting_again_gives_the_same_dataset(push_dataset: tuple[Path, object], tmp_path: Path) -> None:
    out, _ = push_dataset
    again = collect(push_config(tmp_path / "again"))
    assert digest(again.root) == digest(out)  # frames, poses and states, byte for byte


def test_the_same_seed_gives_the_same_episode() -> None:
    with SimTask("push", SimCameraConfig(image_size=32)) as task:
        seed = episode_seed(5, 0)
        first = record_episode(task, seed, 25, 0, 0.3, np.random.default_rng(1))
        second = record_episode(task, seed, 25, 0, 0.3, np.random.default_rng(1))
        other = record_episode(task, episode_seed(5, 1), 25, 0, 0.3, np.random.default_rng(1))
    np.testing.assert_allclose(first.camera_poses, second.camera_poses)
    np.testing.assert_array_equal(first.images["wrist"], second.images["wrist"])
    assert not np.allclose(
        first.extras["observation.environment_state"][0], other.extras["observation.environment_state"][0]
    )


def test_action_noise_changes_the_executed_motion_not_the_labels() -> None:
    with SimTask("push", SimCameraConfig(image_size=32)) as task:
        clean = record_episode(task, 11, 20, 0, 0.0, np.random.default_rng(0))
        noisy = record_episode(task, 11, 20, 0, 0.5, np.random.default_rng(0))
    assert not np.allclose(clean.camera_poses[-1], noisy.camera_poses[-1], atol=1e-3)
    executed = noisy.extras["executed_command"][:-1, :3]
    expert = noisy.extras["expert_command"][:-1, :3]
    assert np.abs(executed - expert).mean() > 0.1
    np.testing.assert_array_equal(noisy.gripper_labels, (noisy.extras["expert_command"][:, 3] > 0).astype(int))


def test_camera_options_change_what_the_camera_sees() -> None:
    def first_frame(camera: SimCameraConfig) -> tuple[np.ndarray, np.ndarray]:
        with SimTask("push", camera) as task:
            step = task.reset(7)
        return step.image, step.camera_pose

    base_image, base_pose = first_frame(SimCameraConfig(image_size=48))
    moved_image, moved_pose = first_frame(SimCameraConfig(image_size=48, mount_offset=(0.0, -0.1, 0.1)))
    np.testing.assert_allclose(moved_pose[:3, 3] - base_pose[:3, 3], [0.0, -0.1, 0.1], atol=1e-6)
    wide_image, _ = first_frame(SimCameraConfig(image_size=48, fov=120))
    grid_image, _ = first_frame(SimCameraConfig(image_size=48, table_texture=TableTexture.GRID))
    tilted_image, tilted_pose = first_frame(SimCameraConfig(image_size=48, tilt=30.0))
    for other in (moved_image, wide_image, grid_image, tilted_image):
        assert np.abs(other.astype(float) - base_image).mean() > 5.0
    # pitched 30 degrees about the world x axis, towards +y (away from the robot), from the same place
    np.testing.assert_allclose(tilted_pose[:3, 3], base_pose[:3, 3], atol=1e-9)
    turn = geometry.relative_transform(base_pose, tilted_pose)
    assert np.degrees(float(geometry.rotation_angle(turn))) == pytest.approx(30.0, abs=1e-6)
    view, base_view = tilted_pose[:3, 2], base_pose[:3, 2]  # camera poses are OpenCV's: the view is +z
    assert view[1] - base_view[1] > 0.4 and view[0] == pytest.approx(base_view[0], abs=1e-9)


@pytest.mark.parametrize("name", ["push-correct", "pick-place", "door-open", "dial-turn"])
def test_leaving_out_the_floor_reflection_changes_no_pixel_the_wrist_camera_sees(name: str) -> None:
    """The default (cheap) rendering skips MuJoCo's mirrored pass for the reflective floor; along an expert's
    episode every image equals the one rendered with the reflection."""
    import mujoco

    camera = SimCameraConfig(image_size=64, tilt=15.0)
    with make_sim_task(name, camera) as task:
        flags = task._renderer.scene.flags
        assert flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == 0
        task.reset(episode_seed(0, 3))
        compared = 0
        for _ in range(40):
            without = task.render()
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 1
            with_reflection = task.render()
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            np.testing.assert_array_equal(without, with_reflection)
            compared += int(without.std() > 0)  # a real view, not a blank frame
            task.step(task.expert_action(), render=False)
        assert compared == 40
    with make_sim_task(name, dataclasses.replace(camera, shadows=True)) as task:
        assert task._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == 1


def test_a_recorded_camera_is_rebuilt_with_defaults_for_options_it_predates() -> None:
    camera = SimCameraConfig(image_size=48, fov=100, mount_offset=(0.0, -0.05, 0.02), tilt=15.0, table_texture="grid")
    record = json.loads(json.dumps(config_to_dict(camera)))  # as a dataset's lmls_config.json holds it
    assert SimCameraConfig.from_record(record) == camera
    del record["tilt"]  # a dataset collected before --tilt existed looked straight down
    assert SimCameraConfig.from_record(record) == dataclasses.replace(camera, tilt=0.0)


def test_a_tilted_camera_still_executes_camera_frame_motions() -> None:
    world_step = np.array([0.01, 0.008, -0.005])
    reached = {}
    for tilt in (0.0, 30.0):
        with SimTask("push", SimCameraConfig(image_size=32, tilt=tilt)) as task:
            task.reset(0)
            pose = task.camera_pose()
            motion = geometry.make_transform(np.eye(3), pose[:3, :3].T @ world_step)  # the step in this camera's frame
            step, _ = task.move_camera(motion, gripper_close=False, substeps=8)
            np.testing.assert_allclose(step.camera_pose[:3, :3], pose[:3, :3], atol=1e-9)  # orientation is fixed
            reached[tilt] = step.camera_pose[:3, 3] - pose[:3, 3]
    # the same world motion whichever way the camera looks, and close to the one asked for
    np.testing.assert_allclose(reached[30.0], reached[0.0], atol=1e-4)
    assert np.linalg.norm(reached[30.0] - world_step) < 0.007


NAMED_TASKS = [name for name in TASKS.names() if not name.startswith("metaworld:")]
"""lmls's own tasks; the 50 metaworld:NAME tasks are checked in one slow test below."""


@pytest.mark.parametrize("name", NAMED_TASKS)
def test_every_registered_task_resets_and_steps(name: str) -> None:
    with make_sim_task(name, SimCameraConfig(image_size=32)) as task:
        step = task.reset(0)
        assert step.image.shape == (32, 32, 3)
        assert geometry.is_se3(step.camera_pose)
        step = task.step(task.expert_action())
        assert step.state.shape == ((39,) if TASKS.get(name).kind == "metaworld" else (7,))
        assert step.image.shape == (32, 32, 3) and geometry.is_se3(step.camera_pose)


def test_unknown_task_lists_the_tasks() -> None:
    with pytest.raises(UnknownNameError, match="unknown task 'pusj'; available: .*push"):
        CollectConfig(task="pusj")
    with pytest.raises(UnknownNameError, match=r"did you mean metaworld:drawer-open-v3( or [^ ]+)*\?$"):
        CollectConfig(task="drawer-open-v3")


def test_every_meta_world_environment_is_a_task_with_its_own_expert() -> None:
    import metaworld
    import metaworld.policies

    assert list(METAWORLD_V3) == sorted(metaworld.ALL_V3_ENVIRONMENTS)  # the pinned Meta-World's, all of them
    for env in METAWORLD_V3:
        spec = TASKS.get(f"metaworld:{env}")
        assert spec.env_name == env and spec.kind == "metaworld" and spec.max_steps == 500
        assert isinstance(getattr(metaworld.policies, spec.policy)(), metaworld.policies.policy.Policy)


def test_a_meta_world_task_collects_from_the_command_line(tmp_path: Path) -> None:
    from lmls.cli import main

    out = tmp_path / "drawer"
    args = ["collect", "--task", "metaworld:drawer-open-v3", "--episodes", "2", "--image-size", "32"]
    assert main([*args, "--tilt", "15", "--out", str(out), "--no-progress"]) == 0
    ds = EpisodeDataset(out)
    assert ds.num_episodes == 2 and all(ds.success(k) for k in range(2)) and ds.image_shape == (32, 32, 3)
    assert ds.episode_info(0)["env"] == "drawer-open-v3"


@pytest.mark.slow
@pytest.mark.parametrize("env", METAWORLD_V3)
def test_every_meta_world_expert_solves_from_the_wrist_camera(env: str) -> None:
    """Each of the 50 environments renders its wrist camera on lmls's camera options, and its scripted expert
    solves at least one of five starts within Meta-World's 500 steps (collect discards the others)."""
    from lmls.envs.expert_run import run_expert

    with make_sim_task(f"metaworld:{env}", SimCameraConfig(image_size=32, tilt=15.0)) as task:
        assert task.camera_id >= 0 and task.render().shape == (32, 32, 3)
        assert geometry.is_se3(task.camera_pose())
        assert any(run_expert(task, episode_seed(0, k), 500, 5) for k in range(5))


def test_too_few_successes_is_an_error_and_writes_nothing(tmp_path: Path) -> None:
    config = CollectConfig(
        task="push",
        episodes=1,
        out=tmp_path / "ds",
        max_steps=3,
        max_attempts=2,
        camera=SimCameraConfig(image_size=32),
        progress=False,
    )
    with pytest.raises(SourceError, match=r"only 0 of 1 episodes succeeded.*2 discarded"):
        collect(config)
    assert not (tmp_path / "ds").exists()


def test_keep_failures_keeps_them(tmp_path: Path) -> None:
    config = CollectConfig(
        task="push",
        episodes=1,
        out=tmp_path / "ds",
        max_steps=3,
        keep_failures=True,
        camera=SimCameraConfig(image_size=32),
        progress=False,
    )
    result = collect(config)
    assert result.kept == 1 and result.discarded == 0
    assert EpisodeDataset(tmp_path / "ds").success(0) is False


def test_a_run_ends_settle_steps_after_it_is_solved_with_the_expert_finished() -> None:
    from types import SimpleNamespace

    from lmls.envs.expert_run import SettleAfterSolved

    expert = SimpleNamespace(done=False)
    expert.finished = lambda: expert.done
    end = SettleAfterSolved(SimpleNamespace(expert=expert), settle_steps=2)
    solved = SimpleNamespace(success=True)
    assert not end.over(SimpleNamespace(success=False)) and not end.over(solved)  # solved, the expert still busy
    expert.done = True
    assert [end.over(solved) for _ in range(3)] == [False, False, True] and end.solved_at == 3
    plain = SettleAfterSolved(SimpleNamespace(expert=object()), settle_steps=0)  # no finished(): done once solved
    assert plain.over(solved) and plain.solved_at == 1


def _expert_run(task: SimTask, seed: int, steps: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(observations, commands) of the task's expert from `seed` for `steps` steps, without rendering."""
    task.reset(seed)
    observations, commands = [], []
    for _ in range(steps):
        observations.append(task._state.copy())
        commands.append(task.expert_action())
        task.step(commands[-1], render=False)
    return observations, commands


def test_an_approach_offset_of_zero_is_the_expert_itself() -> None:
    with SimTask("pick-place", SimCameraConfig(image_size=32)) as task:
        _, plain = _expert_run(task, 5, 60)
        task.offset_approach(0.0)
        _, wrapped = _expert_run(task, 5, 60)
        assert task.expert.dropped_at is not None  # the approach ended (and changed nothing)
    np.testing.assert_array_equal(np.stack(wrapped), np.stack(plain))


def test_an_approach_offset_aims_beside_the_object_then_recovers_onto_it() -> None:
    radius = 0.03
    with SimTask("pick-place", SimCameraConfig(image_size=32)) as task:
        task.offset_approach(radius)
        wrapper, policy = task.expert, task.expert.expert
        observations, commands = _expert_run(task, 7, 150)
        offset, dropped = wrapper.offset.copy(), wrapper.dropped_at
        assert dropped is not None and 0 < dropped < 150
        assert 0.005 < np.linalg.norm(offset) <= radius and offset[2] == 0.0
        for k, (obs, command) in enumerate(zip(observations, commands, strict=True)):
            seen = obs.copy()
            if k < dropped:
                seen[4:7] += offset  # during the approach the expert is shown the displaced puck
            np.testing.assert_array_equal(command, np.clip(policy.get_action(seen), -1, 1), err_msg=f"step {k}")
        # The approach really ended beside the puck: the hand is nearer the displaced puck than the true one.
        hand, puck = observations[dropped][:3], observations[dropped][4:7]
        assert np.linalg.norm(hand[:2] - (puck[:2] + offset[:2])) < np.linalg.norm(hand[:2] - puck[:2])
        task.reset(7)
        assert np.array_equal(task.expert.offset, offset)  # drawn from the reset's seed
        task.reset(8)
        assert not np.array_equal(task.expert.offset, offset)


def test_collect_with_an_approach_offset_records_each_correction(tmp_path: Path) -> None:
    config = dataclasses.replace(push_config(tmp_path / "pp"), task="pick-place", approach_offset=2.0)
    result = collect(config)
    ds = EpisodeDataset(result.root)
    for episode in range(ds.num_episodes):
        info = ds.episode_info(episode)
        assert np.linalg.norm(info["approach_offset_m"]) <= 0.02 and info["approach_dropped_at_step"] > 0
        assert ds.success(episode)
    record = json.loads((result.root / "meta" / "lmls_config.json").read_text())
    assert record["config"]["approach_offset"] == 2.0


@pytest.mark.parametrize(("task", "offset", "message"), [("knob", 1.0, "Meta-World task"), ("push", 11.0, "[0, 10]")])
def test_an_approach_offset_outside_meta_world_or_its_range_is_refused(task: str, offset: float, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        CollectConfig(task=task, approach_offset=offset)


def test_a_collection_whose_encoder_stalls_starts_over_and_gives_the_same_dataset(
    push_dataset: tuple[Path, object], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog
) -> None:
    from test_dataset import _stall_at

    out, _ = push_dataset
    release = _stall_at(monkeypatch, frame=20)  # the first collection's encoder deadlocks mid-episode
    try:
        with caplog.at_level("WARNING", logger="lmls.sources.collect"):
            again = collect(push_config(tmp_path / "again"))
    finally:
        release.set()
    assert any("collecting again from the first episode (try 2 of 3)" in r.getMessage() for r in caplog.records)
    assert digest(again.root) == digest(out)  # the same frames, poses and states, byte for byte
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again"]  # nothing of the abandoned try is left


class _Done:
    def __init__(self, episode: object) -> None:
        self.episode = episode

    def get(self) -> object:
        return self.episode


@pytest.mark.parametrize("experts", [1, 2, 3])
def test_attempts_run_ahead_are_yielded_as_the_serial_loop_records_them(experts: int) -> None:
    """A fake simulator where some attempts fail: the parallel schedule yields the serial loop's episodes (the same
    attempts with the same experts, in order), restarting what it ran ahead with the wrong expert."""
    from lmls.sources.collect import ordered_attempts

    fails = {2, 3, 7, 11, 12, 13}
    started: list[tuple[int, int]] = []

    def submit(attempt: int, expert: int) -> _Done:
        started.append((attempt, expert))
        return _Done((attempt, expert, attempt not in fails))

    def serial() -> list[tuple[int, int, bool]]:
        kept, out = 0, []
        for attempt in range(20):
            out.append((attempt, kept % experts, attempt not in fails))
            kept += attempt not in fails
        return out

    kept = [0]
    got = []
    for episode in ordered_attempts(submit, experts, 20, 4, lambda: kept[0]):
        got.append(episode)
        kept[0] += episode[2]
    assert got == serial()
    assert len(started) > 20 if experts > 1 else len(started) == 20  # run ahead again only where experts alternate


# the obstacle push's case, the same check on another expert and twice as long, runs with `make test-slow`
@pytest.mark.parametrize("task", ["push", pytest.param("obstacle-push", marks=pytest.mark.slow)])
def test_workers_collect_the_same_dataset(task: str, tmp_path: Path) -> None:
    serial = collect(dataclasses.replace(push_config(tmp_path / "serial"), task=task, episodes=3))
    parallel = collect(dataclasses.replace(push_config(tmp_path / "parallel"), task=task, episodes=3, workers=2))
    assert digest(parallel.root) == digest(serial.root)  # frames, poses, states and videos, byte for byte
    assert (parallel.kept, parallel.discarded) == (serial.kept, serial.discarded)


def test_the_first_frame_shows_this_episodes_goal_not_the_last_ones() -> None:
    """The image at a reset is the scene as it is (Meta-World moves its goal marker after its last forward pass,
    which left the previous episode's marker in the first frame): the same as a render after a full forward pass."""
    import mujoco

    with SimTask("push", SimCameraConfig(image_size=48)) as task:
        for k in range(4):
            first = task.reset(episode_seed(3, k)).image
            mujoco.mj_forward(task.env.model, task.env.data)
            np.testing.assert_array_equal(first, task.render(), err_msg=f"episode {k}")
            for _ in range(5):
                task.step(task.expert_action(), render=False)


@pytest.mark.parametrize("name", ["pick-place", "push-correct", "door-open"])
def test_the_contact_test_gives_meta_worlds_answer_at_every_step(name: str) -> None:
    """SimTask replaces Meta-World's `touching_object` (a Python loop over contacts, inside every reward) by one on
    MuJoCo's contact arrays; along an expert's episode, through its grasp, both give the same answer."""
    with make_sim_task(name, SimCameraConfig(image_size=32)) as task:
        env = task.env
        assert env.touching_object.func is metaworld_tasks.touching_object  # installed on this environment
        original = type(env).touching_object
        answers = []
        for seed in (0, 1):
            task.reset(episode_seed(seed, 0))
            for _ in range(80):
                for geom in {int(g) for g in env.data.contact.geom.ravel()}:  # everything in contact now
                    answers.append(original(env, geom))
                    assert env.touching_object(geom) == answers[-1]
                task.step(task.expert_action(), render=False)
        assert not all(answers)
        if name == "pick-place":
            assert any(answers)  # the grasp is in the episode: a True answer was compared too
