"""Import the authors' released recordings (per-frame pickles).

One folder per demonstration, holding one pickle per frame, read in filename
order (numbers compared as numbers, so frame2 comes before frame10). Each pickle
is a dict with
    'p'        position, 3 values (metres)
    'r'        orientation quaternion, xyzw (as scipy reads it)
    'bgr_enc'  the image, cv2-encoded bytes;  or 'bgr' / 'rgb': an (H, W, 3) array.
               The channel order is BGR under all three keys.
    'd'        optional depth (not stored: the method uses RGB only)
and a CSV in the same folder gives the frame index where the gripper closes
(frames from it on are labelled closed; a second number, if any, is where it opens
again). Unpickling can run arbitrary code, so it happens only with --trust-pickle.
"""

from __future__ import annotations

import logging
import pickle
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from lmls import geometry
from lmls.data.episode import Episode
from lmls.data.recordings import natural_key, read_gripper_csv
from lmls.errors import GeometryError, SourceError
from lmls.sources.import_common import OutputConfig, fit_frames, write_episodes

__all__ = ["CONFIG", "ImportOfficialConfig", "read_demonstration", "run"]

log = logging.getLogger(__name__)

PICKLE_SUFFIXES = (".pkl", ".pickle", ".p")
IMAGE_KEYS = ("bgr_enc", "bgr", "rgb")


@dataclass
class ImportOfficialConfig:
    """Import demonstrations recorded in the authors' per-frame pickle format."""

    source: Annotated[Path, tyro.conf.Positional]
    """A demonstration folder, or a folder of demonstration folders."""
    trust_pickle: bool = False
    """Allow unpickling: pickle files can run code, so only pass this for files you trust."""
    fps: int = 30
    """Frame rate of the recordings (the authors' camera ran at 30 Hz)."""
    pose_convention: geometry.CameraConvention = geometry.CameraConvention.OPENCV
    """Axis convention of the recorded poses; opengl (y up, looking along -z) is converted."""
    output: OutputConfig = field(default_factory=lambda: OutputConfig(out=Path("runs/official")))
    """Output dataset."""


def _demo_folders(source: Path) -> list[Path]:
    if not source.is_dir():
        raise SourceError(f"{source}: {'not a folder' if source.exists() else 'no such folder'}")

    def has_pickles(folder: Path) -> bool:
        return any(p.suffix in PICKLE_SUFFIXES for p in folder.iterdir())

    if has_pickles(source):
        return [source]
    folders = sorted((d for d in source.iterdir() if d.is_dir() and has_pickles(d)), key=natural_key)
    if not folders:
        raise SourceError(
            f"{source}: no demonstration folders with per-frame pickle files ({', '.join(PICKLE_SUFFIXES)})"
        )
    return folders


def _decode_image(record: dict, path: Path) -> np.ndarray:
    import cv2

    key = next((k for k in IMAGE_KEYS if k in record), None)
    if key is None:
        raise SourceError(f"{path}: no image under any of {', '.join(IMAGE_KEYS)}")
    value = record[key]
    try:
        if key == "bgr_enc":
            buffer = np.frombuffer(bytes(value), np.uint8) if not isinstance(value, np.ndarray) else value.reshape(-1)
            image = cv2.imdecode(buffer.astype(np.uint8), cv2.IMREAD_COLOR)
        else:
            image = np.asarray(value)
    except (TypeError, ValueError, cv2.error) as err:
        raise SourceError(f"{path}: {key!r} does not hold an image ({type(err).__name__}: {err})") from None
    if image is None:
        raise SourceError(f"{path}: 'bgr_enc' is not a decodable image")
    if image.ndim != 3 or image.shape[2] != 3 or not np.issubdtype(image.dtype, np.number):
        raise SourceError(f"{path}: image under {key!r} has shape {image.shape}, expected (H, W, 3)")
    return np.ascontiguousarray(image[..., ::-1]).astype(np.uint8)  # BGR -> RGB


def read_demonstration(folder: Path, config: ImportOfficialConfig) -> Episode:
    """One demonstration folder as an Episode (only with config.trust_pickle)."""
    if not config.trust_pickle:
        raise SourceError(
            f"{folder}: reading these pickle files would run pickle.load, which can execute code "
            "from the files; pass --trust-pickle if you trust where they came from"
        )
    files = sorted((p for p in folder.iterdir() if p.suffix in PICKLE_SUFFIXES), key=natural_key)
    images, poses, depth_frames = [], [], 0
    for path in files:
        try:
            with path.open("rb") as handle:
                record = pickle.load(handle)
        except Exception as err:  # a damaged pickle can fail in whatever constructor its bytes now name
            raise SourceError(f"{path}: not a readable pickle ({type(err).__name__}: {err})") from None
        if not isinstance(record, dict) or "p" not in record or "r" not in record:
            raise SourceError(f"{path}: expected a dict with 'p' (position) and 'r' (quaternion xyzw)")
        try:
            geometry.check_unit_quaternions(np.asarray(record["r"], float), None)
            pose = geometry.pose_from_position_quat(
                np.asarray(record["p"], float).reshape(3), np.asarray(record["r"], float).reshape(4), "xyzw"
            )
        except (GeometryError, ValueError, TypeError) as err:
            raise SourceError(f"{path}: bad pose: {err}") from None
        poses.append(geometry.to_opencv_camera(pose, config.pose_convention))
        images.append(fit_frames(_decode_image(record, path)[None], config.output.image_size)[0])
        depth_frames += "d" in record
    if len(images) < 2:
        raise SourceError(f"{folder}: a demonstration needs at least 2 frames, found {len(images)}")
    shapes = {im.shape for im in images}
    if len(shapes) > 1:
        raise SourceError(f"{folder}: frames have different sizes {sorted(shapes)}; pass --image-size H W")
    return Episode(
        images={"wrist": np.stack(images)},
        camera_poses=np.stack(poses),
        task=config.output.task or folder.parent.name,
        gripper_labels=read_gripper_csv(folder, len(images)),
        info={"name": folder.name, "source": str(folder), "frames_with_depth_dropped": depth_frames},
    )


def _episodes(config: ImportOfficialConfig) -> Iterator[Episode]:
    for folder in _demo_folders(config.source):
        yield read_demonstration(folder, config)


def run(config: ImportOfficialConfig) -> None:
    folders = _demo_folders(config.source)
    if not config.trust_pickle:
        read_demonstration(folders[0], config)  # raises the --trust-pickle error before anything is written
    root, episodes, frames = write_episodes(
        _episodes(config),
        config.fps,
        config.output,
        "import official",
        config,
        {"kind": "official-pickles", "inputs": str(config.source)},
    )
    print(f"imported {episodes} demonstrations ({frames} frames) -> {root}")


CONFIG = ImportOfficialConfig
