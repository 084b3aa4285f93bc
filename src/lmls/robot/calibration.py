"""`lmls calibrate`: the hand-eye transform T_cr from robot poses and views of a target.

The camera rides on the flange. For pairs i of (flange pose G_i in the base
frame, target pose C_i in the camera frame) the unknown camera mount X (the
camera's pose in the flange frame) satisfies A X = X B with A = G_i^-1 G_j and
B = C_i C_j^-1; OpenCV's `calibrateHandEye` solves it (Tsai, Park, Horaud,
Andreff or Daniilidis). lmls stores T_cr = X^-1 (the flange seen from the
camera), the transform of the paper's T_r = T_cr^-1 T_c T_cr.

The residual reported is the spread of the target's pose in the base frame,
G_i X C_i, which is one fixed pose when everything is exact: RMS translation
(mm) and rotation (deg) about its mean.

Input, one of:
- `pairs.json`: [{"flange_pose": 4x4, "target_pose": 4x4}, ...] (target in the camera frame, OpenCV convention);
- a folder with `poses.json` ([{"image": "000.png", "flange_pose": 4x4}, ...]) and the images, in which a
  checkerboard or ChArUco board is detected (OpenCV) with the given intrinsics.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from lmls import geometry
from lmls.atomic import write_text
from lmls.config_io import read_json
from lmls.errors import ConfigError, SourceError
from lmls.registry import Registry
from lmls.sources import boards

__all__ = [
    "BOARDS",
    "HAND_EYE_METHODS",
    "CalibrateConfig",
    "HandEyeResult",
    "calibrate",
    "check_pairs",
    "detect_board",
    "solve_hand_eye",
    "target_spread",
]

HAND_EYE_METHODS: Registry[str] = Registry("hand-eye method")
"""Name -> the OpenCV flag's name (cv2 is imported only when a calibration runs)."""
for _name in ("tsai", "park", "horaud", "andreff", "daniilidis"):
    HAND_EYE_METHODS.add(_name, f"CALIB_HAND_EYE_{_name.upper()}")

MIN_PAIRS = 3
MIN_ROTATION_DEG = 5.0
"""Pairs whose flange orientations all lie within this of the first cannot fix the mount's rotation."""


@dataclass
class HandEyeResult:
    transform_flange_to_camera: np.ndarray
    """T_cr (4, 4): maps flange-frame points to the camera frame."""
    method: str
    residual_mm: float
    """RMS distance of the target's per-pair base-frame position from its mean, millimetres."""
    residual_deg: float
    """RMS angle of the target's per-pair base-frame orientation from its mean, degrees."""
    pairs: int

    def as_dict(self) -> dict[str, object]:
        return {
            "transform_flange_to_camera": self.transform_flange_to_camera.tolist(),
            "transform_camera_to_flange": geometry.inverse(self.transform_flange_to_camera).tolist(),
            "method": self.method,
            "residual_mm": self.residual_mm,
            "residual_deg": self.residual_deg,
            "pairs": self.pairs,
        }


def check_pairs(flange_poses: np.ndarray, target_poses: np.ndarray, where: str = "calibration pairs") -> None:
    """Raises SourceError on too few pairs or motions that cannot determine the mount."""
    if len(flange_poses) != len(target_poses):
        raise SourceError(f"{where}: {len(flange_poses)} flange poses but {len(target_poses)} target poses")
    if len(flange_poses) < MIN_PAIRS:
        raise SourceError(
            f"{where}: {len(flange_poses)} pairs; hand-eye calibration needs at least {MIN_PAIRS} "
            "(10-20 recommended), taken with the flange rotated about different axes"
        )
    for k, (g, c) in enumerate(zip(flange_poses, target_poses, strict=True)):
        for name, pose in (("flange_pose", g), ("target_pose", c)):
            if not geometry.is_se3(pose, atol=1e-4):
                raise SourceError(f"{where}: pair {k}: {name} is not a rigid transform")
    motions = geometry.relative_transform(flange_poses[0], flange_poses[1:])
    rotvecs = geometry.rotation_vector(motions)
    angles = np.linalg.norm(rotvecs, axis=-1)
    if angles.max() < np.deg2rad(MIN_ROTATION_DEG):
        raise SourceError(
            f"{where}: the flange barely rotates between pairs (at most {np.rad2deg(angles.max()):.1f} deg); "
            f"rotate it by at least {MIN_ROTATION_DEG:.0f} deg about two or more different axes"
        )
    axes = rotvecs[angles > np.deg2rad(1.0)]
    axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    if len(axes) < 2 or np.linalg.svd(axes, compute_uv=False)[1] < 0.1 * np.sqrt(len(axes)):
        raise SourceError(
            f"{where}: every flange rotation is about (nearly) the same axis, which leaves the mount "
            "undetermined along it; add poses rotated about a second, non-parallel axis"
        )


def target_spread(
    flange_poses: np.ndarray, target_poses: np.ndarray, camera_to_flange: np.ndarray
) -> tuple[float, float]:
    """(RMS mm, RMS deg) spread of the target's base-frame pose G_i X C_i over the pairs."""
    in_base = geometry.compose(flange_poses, camera_to_flange, target_poses)
    positions = in_base[:, :3, 3]
    rms_mm = float(np.sqrt(np.mean(np.sum((positions - positions.mean(0)) ** 2, axis=-1))) * 1e3)
    mean_rotation = geometry.project_to_so3(in_base[:, :3, :3].mean(0))
    mean_pose = geometry.make_transform(mean_rotation, positions.mean(0))
    angles = geometry.rotation_distance(mean_pose, in_base)
    return rms_mm, float(np.rad2deg(np.sqrt(np.mean(angles**2))))


def solve_hand_eye(flange_poses: np.ndarray, target_poses: np.ndarray, method: str = "park") -> HandEyeResult:
    """T_cr from (N, 4, 4) flange poses (base frame) and target poses (camera frame) with OpenCV's solver."""
    import cv2

    flange_poses = np.asarray(flange_poses, dtype=np.float64)
    target_poses = np.asarray(target_poses, dtype=np.float64)
    check_pairs(flange_poses, target_poses)
    rotation, translation = cv2.calibrateHandEye(
        list(flange_poses[:, :3, :3]),
        list(flange_poses[:, :3, 3:4]),
        list(target_poses[:, :3, :3]),
        list(target_poses[:, :3, 3:4]),
        method=getattr(cv2, HAND_EYE_METHODS.get(method)),
    )
    if not (np.all(np.isfinite(rotation)) and np.all(np.isfinite(translation))):
        raise SourceError(f"OpenCV's {method} solver returned no solution; try --method tsai or add pairs")
    camera_to_flange = geometry.make_transform(geometry.project_to_so3(rotation), translation.reshape(3))
    rms_mm, rms_deg = target_spread(flange_poses, target_poses, camera_to_flange)
    return HandEyeResult(geometry.inverse(camera_to_flange), method, rms_mm, rms_deg, len(flange_poses))


# --- target detection ----------------------------------------------------------------------


def _checkerboard(image: np.ndarray, config: CalibrateConfig) -> tuple[np.ndarray, np.ndarray] | None:
    return boards.checkerboard_points(image, config.board_cols, config.board_rows, config.square_size)


def _charuco(image: np.ndarray, config: CalibrateConfig) -> tuple[np.ndarray, np.ndarray] | None:
    return boards.charuco_points(
        image, config.board_cols, config.board_rows, config.square_size, config.marker_size, config.aruco_dictionary
    )


BOARDS = Registry("calibration board")
BOARDS.add("checkerboard", _checkerboard)
BOARDS.add("charuco", _charuco)


def detect_board(image: np.ndarray, config: CalibrateConfig) -> np.ndarray | None:
    """The board's pose in the camera frame (4, 4, OpenCV convention), or None where it is not found."""
    found = BOARDS.get(config.board)(image, config)
    if found is None:
        return None
    return boards.pose_from_points(*found, config.camera_matrix, config.distortion_array)


# --- the command ---------------------------------------------------------------------------


@dataclass
class CalibrateConfig:
    """Hand-eye calibration (AX = XB) from flange poses and views of a target."""

    pairs: Annotated[Path, tyro.conf.Positional]
    """pairs.json (flange and target poses), or a folder of board images with poses.json (flange poses)."""
    out: Path | None = None
    """Result JSON (default: hand_eye.json beside the input); `lmls run --hand-eye` reads it."""
    method: Literal["tsai", "park", "horaud", "andreff", "daniilidis", "all"] = "park"
    """OpenCV's solver; all: run every one and keep the smallest residual."""
    board: Literal["checkerboard", "charuco"] = "checkerboard"
    """Target in the images: checkerboard or ChArUco."""
    board_cols: int = 9
    """Inner corners along the board's width (ChArUco: squares - 1); a checkerboard needs cols + rows odd."""
    board_rows: int = 6
    """Inner corners along the board's height (ChArUco: squares - 1)."""
    square_size: float = 0.025
    """Board square side, metres."""
    marker_size: float = 0.018
    """ChArUco marker side, metres."""
    aruco_dictionary: str = "DICT_5X5_100"
    """ChArUco dictionary, an OpenCV cv2.aruco name."""
    intrinsics: tuple[float, float, float, float] | None = None
    """Board images: fx fy cx cy, pixels (required for a folder of images)."""
    distortion: tuple[float, ...] = ()
    """Board images: OpenCV distortion coefficients k1 k2 p1 p2 [k3] (empty: none)."""

    def __post_init__(self) -> None:
        if min(self.board_cols, self.board_rows) < 2 or self.square_size <= 0 or self.marker_size <= 0:
            raise ConfigError("board_cols and board_rows must be >= 2, square_size and marker_size > 0 (metres)")
        if self.board == "checkerboard" and boards.is_symmetric_checkerboard(self.board_cols, self.board_rows):
            raise ConfigError(
                f"a {self.board_cols} x {self.board_rows} checkerboard looks the same turned by 180 degrees, so its "
                "pose flips between views; use one with board_cols + board_rows odd (e.g. 9 x 6) or a ChArUco board"
            )
        if self.board == "charuco" and self.marker_size >= self.square_size:
            raise ConfigError(f"marker_size {self.marker_size} must be smaller than square_size {self.square_size}")

    @property
    def camera_matrix(self) -> np.ndarray:
        if self.intrinsics is None:
            raise ConfigError("detecting a board needs --intrinsics fx fy cx cy (pixels)")
        fx, fy, cx, cy = self.intrinsics
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def distortion_array(self) -> np.ndarray:
        return np.asarray(self.distortion or (0.0, 0.0, 0.0, 0.0), dtype=np.float64)


def _pose(value: object, where: str) -> np.ndarray:
    try:
        pose = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SourceError(f"{where}: not a 4x4 matrix") from None
    if pose.shape != (4, 4):
        raise SourceError(f"{where}: expected a 4x4 matrix, got shape {pose.shape}")
    return pose


def _read_json(path: Path) -> list[dict]:
    return read_json(path, SourceError, expect=list, fix="calibrate reads a JSON list of pose records")


def _check_records(records: list, path: Path) -> None:
    bad = next((k for k, r in enumerate(records) if not isinstance(r, dict)), None)
    if bad is not None:
        raise SourceError(f"{path}: entry {bad} is a JSON {type(records[bad]).__name__}, not an object of poses")


def load_pairs(config: CalibrateConfig) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(flange poses, target poses, notes) from a pairs.json or a folder of board images."""
    import cv2

    path = config.pairs
    if path.is_file():
        records = _read_json(path)
        _check_records(records, path)
        flange = [_pose(r.get("flange_pose"), f"{path}: pair {k}: flange_pose") for k, r in enumerate(records)]
        target = [_pose(r.get("target_pose"), f"{path}: pair {k}: target_pose") for k, r in enumerate(records)]
        return np.array(flange).reshape(-1, 4, 4), np.array(target).reshape(-1, 4, 4), []
    poses = path / "poses.json"
    if not poses.is_file():
        what = "a folder without poses.json" if path.is_dir() else "no such file or folder"
        raise SourceError(f"{path}: {what}; pass a pairs.json file or a folder of board images with poses.json")
    config.camera_matrix  # noqa: B018  # refuses a folder without --intrinsics before any image is read
    records = _read_json(poses)
    _check_records(records, poses)
    flange, target, notes = [], [], []
    for k, record in enumerate(records):
        image_path = path / str(record.get("image", ""))
        image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
        if image is None:
            raise SourceError(f"{poses}: entry {k}: cannot read image {image_path}")
        found = detect_board(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), config)
        if found is None:
            notes.append(f"{image_path.name}: no {config.board} found, skipped")
            continue
        flange.append(_pose(record.get("flange_pose"), f"{poses}: entry {k}: flange_pose"))
        target.append(found)
    return np.array(flange).reshape(-1, 4, 4), np.array(target).reshape(-1, 4, 4), notes


def calibrate(config: CalibrateConfig) -> tuple[HandEyeResult, Path, list[str]]:
    """Solves, writes the result JSON and returns (result, its path, notes on skipped images)."""
    flange, target, notes = load_pairs(config)
    where = str(config.pairs)
    check_pairs(flange, target, where)
    methods = HAND_EYE_METHODS.names() if config.method == "all" else [config.method]
    results = [solve_hand_eye(flange, target, m) for m in methods]
    best = min(results, key=lambda r: (r.residual_mm, r.residual_deg))
    out = config.out or (config.pairs.parent if config.pairs.is_file() else config.pairs) / "hand_eye.json"
    record = best.as_dict() | {
        "input": where,
        "skipped": notes,
        "all_methods": {r.method: {"residual_mm": r.residual_mm, "residual_deg": r.residual_deg} for r in results},
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text(out, json.dumps(record, indent=2) + "\n")
    return best, out, notes
