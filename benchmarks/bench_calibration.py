"""Hand-eye calibration error on synthetic pairs with noise, for every OpenCV method.

    python benchmarks/bench_calibration.py --out results/bench_calibration.json

A known camera mount and a fixed target; N random flange poses (rotations of up
to +-0.5 rad about every axis around a downward-looking hand); each target pose
in the camera is perturbed by Gaussian noise (translation mm, rotation deg). The
error of the recovered T_cr against the truth and the reported residual (the
target's spread in the base frame) are averaged over trials.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from lmls import geometry
from lmls.robot.calibration import HAND_EYE_METHODS, solve_hand_eye

TRUE_CAMERA_TO_FLANGE = geometry.from_rotation_vector(np.array([0.1, -0.2, 1.4]), np.array([0.03, 0.08, 0.02]))
TARGET_IN_BASE = geometry.from_rotation_vector(np.array([3.0, 0.1, 0.0]), np.array([0.6, 0.05, 0.0]))


def synthetic_pairs(rng: np.random.Generator, count: int, noise_mm: float, noise_deg: float):
    flange, target = [], []
    for _ in range(count):
        rotvec = rng.uniform(-0.5, 0.5, 3) + np.array([np.pi, 0.0, 0.0])
        g = geometry.from_rotation_vector(rotvec, rng.uniform([0.4, -0.2, 0.3], [0.7, 0.2, 0.5]))
        c = geometry.compose(geometry.inverse(TRUE_CAMERA_TO_FLANGE), geometry.inverse(g), TARGET_IN_BASE)
        noise = geometry.from_rotation_vector(
            rng.normal(scale=np.deg2rad(noise_deg), size=3), rng.normal(scale=noise_mm / 1e3, size=3)
        )
        flange.append(g)
        target.append(geometry.compose(c, noise))
    return np.array(flange), np.array(target)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=15)
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("results/bench_calibration.json"))
    args = parser.parse_args()
    truth = geometry.inverse(TRUE_CAMERA_TO_FLANGE)
    rows = []
    for noise_mm, noise_deg in ((0.0, 0.0), (0.5, 0.1), (1.0, 0.2), (2.0, 0.5)):
        for method in HAND_EYE_METHODS.names():
            errors_mm, errors_deg, residuals, seconds = [], [], [], []
            for trial in range(args.trials):
                flange, target = synthetic_pairs(np.random.default_rng(trial), args.pairs, noise_mm, noise_deg)
                started = time.perf_counter()
                result = solve_hand_eye(flange, target, method)
                seconds.append(time.perf_counter() - started)
                errors_mm.append(geometry.translation_distance(result.transform_flange_to_camera, truth) * 1e3)
                errors_deg.append(np.rad2deg(geometry.rotation_distance(result.transform_flange_to_camera, truth)))
                residuals.append(result.residual_mm)
            rows.append(
                {
                    "noise_mm": noise_mm,
                    "noise_deg": noise_deg,
                    "method": method,
                    "pairs": args.pairs,
                    "trials": args.trials,
                    "error_mm_mean": float(np.mean(errors_mm)),
                    "error_mm_max": float(np.max(errors_mm)),
                    "error_deg_mean": float(np.mean(errors_deg)),
                    "error_deg_max": float(np.max(errors_deg)),
                    "residual_mm_mean": float(np.mean(residuals)),
                    "solve_ms_mean": float(np.mean(seconds) * 1e3),
                }
            )
            r = rows[-1]
            print(
                f"noise {noise_mm} mm / {noise_deg} deg  {method:10s}  error {r['error_mm_mean']:.2f} mm "
                f"(max {r['error_mm_max']:.2f}), {r['error_deg_mean']:.3f} deg, residual {r['residual_mm_mean']:.2f} mm"
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
