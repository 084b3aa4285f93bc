"""Human-like demonstrators (`lmls collect --demonstrators mixed`): what a style does to the expert's commands,
and what a collection records."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from lmls.cli import main
from lmls.data.dataset import EpisodeDataset
from lmls.envs.human_like import HESITATION_GAIN, STYLES, TREMOR_STILL, DemoStyle, HumanLike
from lmls.envs.sim_camera import SimCameraConfig
from lmls.errors import ConfigError
from lmls.sources.collect import CollectConfig, collect

EXPERT = np.array([0.8, -0.4, 0.2, -1.0], np.float32)


def _style(**changes: object) -> DemoStyle:
    """A style that does nothing but pass the expert's commands on at full pace (changes make it do more)."""
    plain = DemoStyle(
        style="brisk",
        speed=1.0,
        sway=0.0,
        period=30.0,
        phase=0.0,
        pause_rate=0.0,
        pause_steps=(3, 3),
        grasp_pause=0.0,
        hesitation_rate=0.0,
        tremor=0.0,
        approach_cm=0.0,
    )
    return dataclasses.replace(plain, **changes)


def _commands(style: DemoStyle, expert: list[np.ndarray], seed: int = 0) -> np.ndarray:
    person = HumanLike(style, np.random.default_rng(seed))
    return np.stack([person.command(c) for c in expert])


def test_a_plain_style_passes_the_experts_commands_on_and_a_pace_scales_their_motion() -> None:
    np.testing.assert_array_equal(_commands(_style(), [EXPERT] * 5), np.stack([EXPERT] * 5))
    slow = _commands(_style(speed=0.5), [EXPERT] * 5)
    np.testing.assert_allclose(slow[:, :3], 0.5 * np.stack([EXPERT[:3]] * 5), rtol=1e-6)
    np.testing.assert_array_equal(slow[:, 3], EXPERT[3])  # the gripper command is the expert's
    knob = np.array([0.2, 0.0, -0.4, 1.0, 0.6])  # [dx, dy, dz, grip, dyaw]: the wrist's yaw is paced too
    np.testing.assert_allclose(_commands(_style(speed=0.5), [knob])[0], [0.1, 0.0, -0.2, 1.0, 0.3])
    swaying = _commands(_style(speed=0.6, sway=0.25, period=8.0), [EXPERT] * 8)
    pace = swaying[:, 0] / EXPERT[0]
    np.testing.assert_allclose(pace, 0.6 * (1 + 0.25 * np.sin(2 * np.pi * np.arange(8) / 8)), rtol=1e-5)


def test_a_pause_holds_the_hand_still_with_the_experts_gripper_command() -> None:
    closing = [EXPERT] * 3 + [np.array([0.8, -0.4, 0.2, 1.0], np.float32)] * 6
    held = _commands(_style(grasp_pause=1.0, pause_steps=(3, 3)), closing)
    np.testing.assert_array_equal(held[3:6, :3], 0.0)  # the gripper command changed at step 3: a pause of 3 steps
    np.testing.assert_array_equal(held[:, 3], [c[3] for c in closing])
    np.testing.assert_allclose(held[6:, :3], np.stack([EXPERT[:3]] * 3))
    person = HumanLike(_style(pause_rate=1.0, pause_steps=(2, 2)), np.random.default_rng(0))
    moving = [person.command(EXPERT) for _ in range(6)]
    assert all(np.all(c[:3] == 0.0) for c in moving) and person.pauses == 3


def test_a_hesitation_backs_off_then_the_expert_goes_on() -> None:
    person = HumanLike(_style(hesitation_rate=0.3), np.random.default_rng(0))
    commands = np.stack([person.command(EXPERT) for _ in range(40)])
    backing = np.isclose(commands[:, 0], HESITATION_GAIN * EXPERT[0])
    assert person.hesitations >= 4 and person.hesitations <= backing.sum() <= 2 * person.hesitations
    np.testing.assert_allclose(commands[backing, :3], HESITATION_GAIN * np.stack([EXPERT[:3]] * int(backing.sum())))
    np.testing.assert_allclose(commands[~backing, :3], np.stack([EXPERT[:3]] * int((~backing).sum())))


def test_tremor_is_correlated_noise_that_grows_with_the_motion() -> None:
    moving = _commands(_style(tremor=0.3), [np.array([1.0, 0.0, 0.0, -1.0])] * 4000)[:, :3] - [1.0, 0.0, 0.0]
    assert 0.25 < moving.std() < 0.35  # 0.3 cm a step, in Meta-World's 1 cm units
    lag_one = np.corrcoef(moving[:-1, 1], moving[1:, 1])[0, 1]
    assert 0.7 < lag_one < 0.9  # the hand drifts: one step's tremor carries into the next
    still = _commands(_style(tremor=0.3), [np.zeros(4)] * 4000)[:, :3]
    assert 0.8 * TREMOR_STILL * 0.3 < still.std() < 1.2 * TREMOR_STILL * 0.3
    knob = HumanLike(_style(tremor=0.3), np.random.default_rng(0), unit_m=0.02)  # 2 cm a unit: half the units
    on_knob = np.stack([knob.command(np.array([1.0, 0, 0, -1.0, 0])) for _ in range(4000)])[:, 1:3]
    assert 0.12 < on_knob.std() < 0.18


def test_styles_are_drawn_evenly_within_their_ranges_and_reproducibly() -> None:
    draws = [DemoStyle.draw(np.random.default_rng([4, k, 2])) for k in range(300)]
    counts = Counter(d.style for d in draws)
    assert set(counts) == set(STYLES) and min(counts.values()) > 70
    for d in draws:
        ranges = STYLES[d.style]
        for name in ("speed", "sway", "period", "pause_rate", "hesitation_rate", "tremor", "approach_cm"):
            low, high = getattr(ranges, name)
            assert low <= getattr(d, name) <= high, (d.style, name)
    assert DemoStyle.draw(np.random.default_rng([4, 7, 2])) == draws[7]
    assert {DemoStyle.draw(np.random.default_rng([4, k, 2]), approach=False).approach_cm for k in range(20)} == {0.0}


def test_a_mixed_collection_records_each_demonstrator_and_what_it_executed(tmp_path: Path) -> None:
    config = CollectConfig(
        task="pick-place",
        episodes=4,
        out=tmp_path / "mixed",
        seed=5,
        demonstrators="mixed",
        camera=SimCameraConfig(image_size=32),
        progress=False,
    )
    ds = EpisodeDataset(collect(config).root)
    styles, held_steps, misfit = [], 0, {"executed": 0.0, "expert": 0.0}
    for episode in range(ds.num_episodes):
        info = ds.episode_info(episode)
        demonstrator = info["demonstrator"]
        styles.append(demonstrator["style"])
        assert demonstrator["style"] in STYLES and ds.success(episode)
        assert np.linalg.norm(info["approach_offset_m"]) <= demonstrator["approach_cm"] / 100 + 1e-5
        expert = ds.feature(episode, "expert_command")
        executed = ds.feature(episode, "executed_command")
        np.testing.assert_array_equal(executed[:-1, 3], expert[:-1, 3])  # the gripper is the expert's
        assert np.abs(executed[:-1, :3] - expert[:-1, :3]).mean() > 0.01  # the person's hand, not the expert's
        # The camera poses record what was executed: the camera's path follows the executed commands (1 cm a
        # unit, with the hand's lag) far more closely than the expert's.
        path = ds.camera_poses(episode)[:, :3, 3] - ds.camera_poses(episode)[0, :3, 3]
        for name, commands in (("executed", executed), ("expert", expert)):
            integrated = np.vstack([np.zeros(3), np.cumsum(commands[:-1, :3] * 0.01, axis=0)])
            misfit[name] += float(np.linalg.norm(path - integrated, axis=1).mean())
        held_steps += int((np.linalg.norm(executed[:-1, :3], axis=1) < 0.05).sum())
    assert held_steps > 0  # some demonstrator paused
    assert misfit["executed"] < 0.8 * misfit["expert"], misfit
    source = json.loads((ds.root / "meta" / "info.json").read_text())["lmls"]["source"]
    assert source["demonstrators"] == "mixed"
    record = json.loads((ds.root / "meta" / "lmls_config.json").read_text())
    assert record["config"]["demonstrators"] == "mixed"


def test_an_expert_collection_records_no_demonstrator(tmp_path: Path) -> None:
    config = CollectConfig(
        task="push", episodes=1, out=tmp_path / "expert", seed=5, camera=SimCameraConfig(image_size=32), progress=False
    )
    ds = EpisodeDataset(collect(config).root)
    assert "demonstrator" not in ds.episode_info(0) and "approach_offset_m" not in ds.episode_info(0)
    assert "demonstrators" not in json.loads((ds.root / "meta" / "info.json").read_text())["lmls"]["source"]
    np.testing.assert_array_equal(ds.feature(0, "executed_command")[:-1], ds.feature(0, "expert_command")[:-1])


def test_mixed_demonstrators_with_an_approach_offset_or_an_unknown_regime_are_refused(capsys) -> None:
    with pytest.raises(ConfigError, match="draws each episode's approach offset"):
        CollectConfig(task="pick-place", demonstrators="mixed", approach_offset=1.0)
    assert main(["collect", "--demonstrators", "people"]) != 0
    message = capsys.readouterr().err
    assert "people" in message and "expert" in message and "mixed" in message


@pytest.mark.slow
@pytest.mark.parametrize("task", ["push-correct", "pick-place", "door-open", "dial-turn", "obstacle-push", "knob"])
def test_mixed_demonstrators_solve_every_bench_task(task: str, tmp_path: Path) -> None:
    """Most human-like attempts still solve the task (collect discards the others), on every task of the bench."""
    config = CollectConfig(
        task=task,
        episodes=6,
        out=tmp_path / task,
        seed=9,
        demonstrators="mixed",
        max_attempts=9,
        camera=SimCameraConfig(image_size=32),
        progress=False,
    )
    result = collect(config)
    assert result.kept == 6 and result.discarded <= 3
    ds = EpisodeDataset(result.root)
    paused = [ds.episode_info(e)["demonstrator"]["pauses_taken"] for e in range(ds.num_episodes)]
    assert sum(paused) > 0
