"""Timing of `lmls run`'s loop on the simulated Panda: 5 Hz control, 100 Hz set-points, real time.

    python benchmarks/bench_robot_loop.py --steps 50 --out results/bench_robot_loop.json
    python benchmarks/bench_robot_loop.py --checkpoint runs/demo/push-run   # a real controller's act() in the loop

Without --checkpoint the controller is scripted (a slow circle in the camera
plane, no network), so the numbers are the loop's own: rendering, IK, safety
filters and set-point streaming. With one, its act() runs every control step.
Reported: set-point lateness (mean, p50, p99, max; a set-point more than half
a period late is a missed deadline), control-tick lateness, per-step compute
time, and the machine's load average, since timings on a shared CPU are noisy.

    python benchmarks/bench_robot_loop.py --estops 20 --out results/bench_estop.json

--estops N instead runs N short real-time runs, each stopped by a Ctrl-C (SIGINT) sent from another thread at a
random moment, and reports the e-stop's latency: from the trip to the last set-point sent after it, and from the
trip to the arm's stop command.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from lmls import geometry
from lmls.arm.panda_scene import PandaSceneConfig
from lmls.control.controller import Action
from lmls.envs.sim_arm import SimArm
from lmls.machine import describe
from lmls.robot.loop import RobotSetup, RunConfig, drive


class Circle:
    """Moves the camera round a 3 cm circle in its image plane, one arc per control step."""

    def __init__(self, steps_per_turn: int = 25, radius: float = 0.03) -> None:
        self.k = 0
        self.step = 2 * np.pi * radius / steps_per_turn
        self.turn = steps_per_turn

    def reset(self, seed: int | None = None) -> None:
        self.k = 0

    def act(self, image: np.ndarray, goal: np.ndarray) -> Action:
        angle = 2 * np.pi * self.k / self.turn
        self.k += 1
        shift = self.step * np.array([np.cos(angle), np.sin(angle), 0.0])
        return Action(geometry.make_transform(np.eye(3), shift), gripper_close=False)


def estop_trials(trials: int, image_size: int, seed: int = 0) -> dict[str, object]:
    """`trials` runs of the circle, each tripped by SIGINT at a random moment between 0.3 and 1.3 s in."""
    import signal
    import threading

    rng = np.random.default_rng(seed)
    latencies, to_stop = [], []
    arm = SimArm(PandaSceneConfig(image_size=image_size))
    goal = arm.read()
    with tempfile.TemporaryDirectory() as work:
        for k in range(trials):
            arm.reset()
            config = RunConfig(checkpoint=Path(work), goal=Path(work) / "g.png", max_steps=20, keys=False)
            timer = threading.Timer(float(rng.uniform(0.3, 1.3)), os.kill, (os.getpid(), signal.SIGINT))
            timer.start()
            result = drive(config, Circle(), RobotSetup(arm, arm, arm.model, arm.hand_eye()), goal, Path(work) / f"{k}")
            timer.join()
            info = json.loads((result.out / "run_info.json").read_text())
            assert result.stopped_by == "e-stop", result.stopped_by
            latencies.append(info["estop_latency_ms"])
            to_stop.append(info["estop_to_stop_ms"])
    arm.close()

    def summary(values: list[float]) -> dict[str, float]:
        return {"mean": float(np.mean(values)), "p50": float(np.median(values)), "max": float(np.max(values))}

    return {
        "trials": trials,
        "trip_to_last_setpoint_ms": summary(latencies),
        "trip_to_stop_command_ms": summary(to_stop),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=50, help="control steps (at 5 Hz: 10 s)")
    parser.add_argument("--image-size", type=int, default=128, help="wrist-camera image side, pixels")
    parser.add_argument("--checkpoint", type=Path, default=None, help="a checkpoint whose controller acts")
    parser.add_argument("--estops", type=int, default=0, help="measure the e-stop over this many tripped runs")
    parser.add_argument("--out", type=Path, default=Path("results/bench_robot_loop.json"))
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    machine = {**describe(), "load_average": os.getloadavg()}
    if args.estops:
        record = {"machine": machine, "setpoint_hz": 100.0, "control_hz": 5.0, **estop_trials(args.estops, 64)}
        print(json.dumps(record, indent=2))
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=2) + "\n")
        return
    image_size = args.image_size
    controller = Circle()
    if args.checkpoint is not None:
        from lmls.control.loading import load_controller
        from lmls.models.checkpoint import load_checkpoint_config

        image_size = int(load_checkpoint_config(args.checkpoint)["model"]["image_shape"][0])
        controller = load_controller(args.checkpoint)
    arm = SimArm(PandaSceneConfig(image_size=image_size))
    goal = arm.read()
    with tempfile.TemporaryDirectory() as work:
        config = RunConfig(checkpoint=Path(work), goal=Path(work) / "goal.png", max_steps=args.steps, keys=False)
        started = time.perf_counter()
        result = drive(config, controller, RobotSetup(arm, arm, arm.model, arm.hand_eye()), goal, Path(work) / "run")
        wall = time.perf_counter() - started
        info = json.loads((result.out / "run_info.json").read_text())
    arm.close()
    record = {
        "machine": machine,
        "controller": "scripted circle" if args.checkpoint is None else str(args.checkpoint),
        "image_size": image_size,
        "control_hz": config.control_hz,
        "setpoint_hz": config.setpoint_hz,
        "steps": result.steps,
        "wall_seconds": wall,
        "timing": result.timing,
        "safety_events": len(info["safety_events"]),
    }
    print(json.dumps(record, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
