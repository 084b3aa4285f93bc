"""Camera poses for every frame of a video by structure from motion (pycolmap, CPU).

Each input (a video PyAV decodes, or a folder of image frames sorted by name)
becomes one episode: SIFT features, sequential (or exhaustive) matching, COLMAP's
incremental mapper with one shared camera, and the largest reconstruction kept.
COLMAP gives cam_from_world in the OpenCV convention; its inverse is the stored
`transform_camera_to_world`. SfM is up to scale: a known distance between two
frames' camera centres, or a checkerboard seen in two or more frames (PnP with
the reconstruction's intrinsics), fixes metres. Frames that fail to register are
interpolated between registered neighbours or dropped. Frame indices in options
and reports count the input's frames (before --every).
"""

from __future__ import annotations

import enum
import logging
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from lmls import geometry
from lmls.data.episode import GRIPPER_UNLABELLED, Episode
from lmls.data.recordings import natural_key
from lmls.errors import ConfigError, SourceError
from lmls.sources import boards
from lmls.sources.import_common import OutputConfig, write_episodes
from lmls.sources.import_frames import IMAGE_SUFFIXES

__all__ = [
    "CameraModel",
    "Matching",
    "MissingFrames",
    "SfmConfig",
    "SfmResult",
    "VideoSfm",
    "fill_missing_poses",
    "run_sfm",
]

log = logging.getLogger(__name__)

DEFAULT_FOLDER_FPS = 30.0
"""Frame rate assumed for a folder of images when --fps is not given."""
MIN_FEATURES_PER_FRAME = 50
"""Fewer SIFT features than this per frame on average means too little texture to reconstruct."""


class CameraModel(str, enum.Enum):
    """COLMAP camera model shared by every frame of a video."""

    SIMPLE_PINHOLE = "SIMPLE_PINHOLE"
    PINHOLE = "PINHOLE"
    SIMPLE_RADIAL = "SIMPLE_RADIAL"
    RADIAL = "RADIAL"
    OPENCV = "OPENCV"


class Matching(str, enum.Enum):
    """Which frame pairs are matched."""

    SEQUENTIAL = "sequential"
    """Each frame with the next --overlap frames (video)."""
    EXHAUSTIVE = "exhaustive"
    """Every pair (slow: quadratic in the number of frames)."""


class MissingFrames(str, enum.Enum):
    """What happens to frames that do not register."""

    INTERPOLATE = "interpolate"
    """Poses interpolated between registered neighbours; leading/trailing ones are dropped."""
    DROP = "drop"
    """The frames are left out of the episode."""


@dataclass
class SfmConfig:
    """Recover camera poses of videos by structure from motion and write an lmls dataset."""

    inputs: Annotated[list[Path], tyro.conf.Positional]
    """Videos (any format PyAV reads) or folders of image frames (sorted by name); one episode each."""
    # Frames
    every: int = 1
    """Use every N-th frame of the input."""
    fps: float | None = None
    """Input frame rate, frames/s (None: the video's own; 30 for image folders)."""
    min_frames: int = 8
    """Fewest frames (after --every) an input must have."""
    # Features and matching
    max_image_size: int = 1024
    """Longest image side for feature extraction, pixels (larger frames are downscaled for SIFT)."""
    max_features: int = 4096
    """Most SIFT features per frame."""
    use_upsampled_octave: bool = True
    """Also detect SIFT features at twice the image size (COLMAP's default: more features, slower)."""
    matching: Matching = Matching.SEQUENTIAL
    """Frame pairs to match: sequential suits video; exhaustive matches every pair."""
    overlap: int = 10
    """Sequential matching: frames each frame is matched with, forward in time."""
    # Camera
    camera_model: CameraModel = CameraModel.SIMPLE_RADIAL
    """One camera shared by all frames, its parameters estimated (ignored with --intrinsics)."""
    intrinsics: tuple[float, float, float, float] | None = None
    """Fixed pinhole intrinsics fx fy cx cy, pixels of the input frames (None: estimated)."""
    # Scale
    known_distance: tuple[int, int, float] | None = None
    """I J METRES: the distance between the camera centres of input frames I and J (in every input), metres."""
    board: tuple[int, int, float] | None = None
    """Checkerboard target COLS ROWS SQUARE: inner corners per row and per column, square size in metres."""
    board_max_frames: int = 40
    """Registered frames (evenly spaced) searched for the checkerboard."""
    allow_unscaled: bool = False
    """Without --known-distance or --board, write translations in arbitrary SfM units (not metres)."""
    # Registration
    missing: MissingFrames = MissingFrames.INTERPOLATE
    """Frames that fail to register: interpolate between registered neighbours, or drop."""
    min_registered_fraction: float = 0.5
    """Fail if fewer than this fraction of the frames register (0-1)."""
    threads: int = 2
    """CPU threads for feature extraction, matching and mapping."""
    seed: int = 0
    """Random seed of COLMAP's RANSAC and mapper."""
    output: OutputConfig = field(default_factory=lambda: OutputConfig(out=Path("runs/sfm")))
    """Output dataset (--out, --overwrite, --task)."""

    def __post_init__(self) -> None:
        if not self.inputs:
            raise ConfigError("inputs must name at least one video file or folder of frames")
        self.matching, self.missing = Matching(self.matching), MissingFrames(self.missing)
        self.camera_model = CameraModel(self.camera_model)
        for name, low in (("every", 1), ("min_frames", 3), ("max_image_size", 64), ("max_features", 64)):
            if getattr(self, name) < low:
                raise ConfigError(f"{name} must be >= {low}, got {getattr(self, name)}")
        for name in ("overlap", "threads", "board_max_frames"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.fps is not None and self.fps <= 0:
            raise ConfigError(f"fps must be > 0 frames/s, got {self.fps}")
        if not 0.0 < self.min_registered_fraction <= 1.0:
            raise ConfigError(f"min_registered_fraction must be in (0, 1], got {self.min_registered_fraction}")
        if self.intrinsics is not None and min(self.intrinsics) <= 0:
            raise ConfigError(f"intrinsics fx fy cx cy must be positive pixels, got {self.intrinsics}")
        self._validate_scale()

    def _validate_scale(self) -> None:
        if self.known_distance is not None:
            first, second, metres = self.known_distance
            if first < 0 or second < 0 or first == second or metres <= 0:
                raise ConfigError(
                    f"known_distance needs two different frames >= 0 and metres > 0, got {first, second, metres}"
                )
            if first % self.every or second % self.every:
                raise ConfigError(f"known_distance frames {first} and {second} must be multiples of every={self.every}")
        if self.board is not None and (min(self.board[:2]) < 2 or self.board[0] == self.board[1] or self.board[2] <= 0):
            raise ConfigError(
                f"board needs >= 2 inner corners each way, different counts (a square board's orientation "
                f"is ambiguous) and a square > 0 m, got {self.board}"
            )
        if self.known_distance is not None and self.board is not None:
            raise ConfigError("give one of known_distance and board, not both")
        if self.known_distance is None and self.board is None and not self.allow_unscaled:
            raise ConfigError(
                "SfM poses are only known up to scale: give --known-distance I J METRES or "
                "--board COLS ROWS SQUARE_METRES, or pass --allow-unscaled to keep SfM units"
            )


@dataclass
class VideoSfm:
    """What structure from motion recovered for one input."""

    source: Path
    total_frames: int
    """Frames used (after --every)."""
    registered_frames: int
    interpolated: list[int]
    """Input frame indices whose poses were interpolated."""
    dropped: list[int]
    """Input frame indices left out of the episode."""
    scale: float
    """Metres per SfM unit (1.0 when unscaled)."""
    scale_method: str
    """known-distance, board or none."""
    scale_spread: float | None
    """Board: relative standard deviation of the per-pair scales; None otherwise."""
    reprojection_error: float
    """Mean reprojection error, pixels."""
    mean_track_length: float
    """Mean number of frames observing a 3-d point."""

    def as_info(self) -> dict[str, object]:
        return {k: str(v) if isinstance(v, Path) else v for k, v in self.__dict__.items()}


@dataclass
class SfmResult:
    """The outcome of `run_sfm`."""

    videos: list[VideoSfm]
    missing: MissingFrames
    seconds: float
    root: Path

    @property
    def registered_frames(self) -> int:
        return sum(v.registered_frames for v in self.videos)

    @property
    def total_frames(self) -> int:
        return sum(v.total_frames for v in self.videos)


# --- Reading frames --------------------------------------------------------------------------


def read_frames(path: Path, config: SfmConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """(frames (T, H, W, 3) uint8 RGB, input frame indices (T,), input fps) of every --every-th frame."""
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder; pass a video file or a folder of image frames")
    read = _read_folder if path.is_dir() else _read_video
    images, indices, own_fps = read(path, config.every)
    fps = config.fps or own_fps or DEFAULT_FOLDER_FPS
    if len(images) < config.min_frames:
        raise SourceError(
            f"{path}: {len(images)} frames after every={config.every}, SfM needs at least {config.min_frames}; "
            "use a longer video or a smaller --every"
        )
    return images, indices, float(fps)


def _read_video(path: Path, every: int) -> tuple[np.ndarray, np.ndarray, float | None]:
    import av

    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            rate = float(stream.average_rate) if stream.average_rate else None
            kept = [(i, f.to_ndarray(format="rgb24")) for i, f in enumerate(container.decode(stream)) if i % every == 0]
    except (av.error.FFmpegError, IndexError) as err:
        raise SourceError(
            f"{path}: cannot decode as a video ({err}); pass a video file or a folder of images"
        ) from None
    if not kept:
        return np.zeros((0, 2, 2, 3), np.uint8), np.zeros(0, np.int64), rate
    return np.stack([f for _, f in kept]), np.array([i for i, _ in kept]), rate


def _read_folder(path: Path, every: int) -> tuple[np.ndarray, np.ndarray, float | None]:
    import cv2

    names = sorted((p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=natural_key)
    frames = []
    for name in names[::every]:
        image = cv2.imread(str(name), cv2.IMREAD_COLOR)
        if image is None:
            raise SourceError(f"{name}: cannot read image")
        frames.append(image[..., ::-1])
    if len({f.shape for f in frames}) > 1:
        raise SourceError(f"{path}: images have different sizes; SfM needs one camera")
    indices = np.arange(0, len(names), every)
    return (np.stack(frames) if frames else np.zeros((0, 2, 2, 3), np.uint8)), indices, None


# --- Reconstruction --------------------------------------------------------------------------


@dataclass
class _Reconstruction:
    poses: dict[int, np.ndarray]
    """Position in the sampled frames -> transform_camera_to_world, SfM units."""
    camera_matrix: np.ndarray
    distortion: np.ndarray
    reprojection_error: float
    mean_track_length: float


def _distortion(model: str, params: np.ndarray) -> np.ndarray:
    """OpenCV distortion (k1, k2, p1, p2) of a COLMAP camera."""
    coefficients = np.zeros(4)
    if model == "SIMPLE_RADIAL":
        coefficients[0] = params[3]
    elif model == "RADIAL":
        coefficients[:2] = params[3:5]
    elif model == "OPENCV":
        coefficients[:] = params[4:8]
    return coefficients


def _options(config: SfmConfig) -> tuple[object, object, object]:
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE" if config.intrinsics else config.camera_model.value
    if config.intrinsics:
        reader.camera_params = ",".join(str(v) for v in config.intrinsics)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size, extraction.num_threads = config.max_image_size, config.threads
    extraction.sift.max_num_features = config.max_features
    extraction.sift.first_octave = -1 if config.use_upsampled_octave else 0
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads, mapping.random_seed, mapping.extract_colors = config.threads, config.seed, False
    if config.intrinsics:
        mapping.ba_refine_focal_length = mapping.ba_refine_extra_params = False
        mapping.mapper.abs_pose_refine_focal_length = mapping.mapper.abs_pose_refine_extra_params = False
    return reader, extraction, mapping


def _match(database: Path, config: SfmConfig) -> None:
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = config.threads
    if config.matching is Matching.EXHAUSTIVE:
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
        return
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap, pairing.quadratic_overlap, pairing.num_threads = config.overlap, False, config.threads
    pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)


def reconstruct(frames: np.ndarray, config: SfmConfig, source: Path) -> _Reconstruction:
    """Runs feature extraction, matching and incremental mapping; keeps the largest model."""
    import cv2
    import pycolmap

    pycolmap.logging.minloglevel = 2  # warnings and errors only
    pycolmap.set_random_seed(config.seed)
    reader, extraction, mapping = _options(config)
    with tempfile.TemporaryDirectory(prefix="lmls-sfm-") as work:
        images, database = Path(work) / "images", Path(work) / "database.db"
        images.mkdir()
        for k, frame in enumerate(frames):
            cv2.imwrite(str(images / f"{k:06d}.png"), frame[..., ::-1])
        pycolmap.extract_features(
            database, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
            extraction_options=extraction, device=pycolmap.Device.cpu,
        )  # fmt: skip
        with pycolmap.Database.open(database) as db:
            features = db.num_keypoints() / max(db.num_images(), 1)
        if features < MIN_FEATURES_PER_FRAME:
            raise SourceError(
                f"{source}: too little texture: {features:.0f} SIFT features per frame on average, at least "
                f"{MIN_FEATURES_PER_FRAME} are needed; film a textured, well-lit scene or raise --max-image-size"
            )
        _match(database, config)
        models = pycolmap.incremental_mapping(database, images, Path(work) / "sparse", mapping)
    if not models:
        raise SourceError(
            f"{source}: no reconstruction ({features:.0f} features per frame): too little texture, "
            "motion blur or too little camera motion; film a textured scene, move slower, or try "
            "--matching exhaustive / a larger --max-image-size"
        )
    model = max(models.values(), key=lambda m: m.num_reg_images())
    poses = {
        int(Path(image.name).stem): geometry.inverse(image.cam_from_world().matrix())
        for image in model.images.values()
        if image.has_pose
    }
    camera = next(iter(model.cameras.values()))
    return _Reconstruction(
        poses=poses,
        camera_matrix=np.asarray(camera.calibration_matrix(), dtype=np.float64),
        distortion=_distortion(camera.model_name, np.asarray(camera.params)),
        reprojection_error=float(model.compute_mean_reprojection_error()),
        mean_track_length=float(model.compute_mean_track_length()),
    )


# --- Missing frames --------------------------------------------------------------------------


def fill_missing_poses(
    total: int, registered: dict[int, np.ndarray], mode: MissingFrames | str
) -> tuple[np.ndarray, np.ndarray, list[int], list[int]]:
    """(kept positions (K,), poses (K, 4, 4), interpolated positions, dropped positions)
    for `total` frames of which `registered` (position -> pose) registered.

    interpolate: unregistered frames between registered ones get poses from
    `geometry.interpolate_poses`; those before the first or after the last are dropped.
    drop: only the registered frames are kept.
    """
    mode = MissingFrames(mode)
    known = np.array(sorted(registered), dtype=np.int64)
    if len(known) < 2:
        raise SourceError(f"only {len(known)} of {total} frames registered; at least 2 are needed")
    if mode is MissingFrames.DROP:
        kept = known
        poses = np.stack([registered[k] for k in kept])
    else:
        kept = np.arange(known[0], known[-1] + 1)
        poses = geometry.interpolate_poses(known, np.stack([registered[k] for k in known]), kept)
        for k in known:  # exact poses where known (interpolation at a knot is exact up to rounding)
            poses[k - known[0]] = registered[k]
    kept_set = set(kept.tolist())
    interpolated = [k for k in kept.tolist() if k not in registered]
    dropped = [k for k in range(total) if k not in kept_set]
    return kept, poses, interpolated, dropped


# --- Scale -----------------------------------------------------------------------------------


def _known_distance_scale(recon: _Reconstruction, config: SfmConfig, indices: np.ndarray, source: Path) -> float:
    first, second, metres = config.known_distance  # type: ignore[misc]
    positions = {int(i): k for k, i in enumerate(indices)}
    for frame in (first, second):
        if positions.get(frame) not in recon.poses:
            registered = sorted(int(indices[k]) for k in recon.poses)
            raise SourceError(
                f"{source}: known_distance frame {frame} is not a registered frame; pick two of the "
                f"{len(registered)} registered frames ({registered[0]}..{registered[-1]})"
            )
    a, b = recon.poses[positions[first]], recon.poses[positions[second]]
    distance = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    if distance < 1e-9:
        raise SourceError(
            f"{source}: frames {first} and {second} have the same camera centre; pick frames further apart"
        )
    return metres / distance


def _board_poses(
    frames: np.ndarray, recon: _Reconstruction, board: tuple[int, int, float], limit: int
) -> dict[int, np.ndarray]:
    """Position -> transform_board_to_camera (metres) for registered frames that show the board.

    OpenCV may order a board's corners from either end; each detection takes the order
    whose board rotation in the SfM world agrees with the first detection's.
    """
    cols, rows, square = board
    candidates = sorted(recon.poses)
    chosen = [candidates[i] for i in np.unique(np.linspace(0, len(candidates) - 1, limit).round().astype(int))]
    poses: dict[int, np.ndarray] = {}
    reference = None  # transform_board_to_world (SfM units) of the first detection
    for k in chosen:
        found = boards.checkerboard_points(frames[k], cols, rows, square, fast=True)
        if found is None:
            continue
        grid, corners = found
        options = [
            pose
            for ordered in (corners, corners[::-1].copy())
            if (pose := boards.pose_from_points(grid, ordered, recon.camera_matrix, recon.distortion)) is not None
        ]
        if not options:
            continue
        if reference is None:
            reference = geometry.compose(recon.poses[k], options[0])
        disagreement = [
            geometry.rotation_angle(geometry.relative_transform(reference, recon.poses[k] @ o)) for o in options
        ]
        poses[k] = options[int(np.argmin(disagreement))]
    return poses


def _board_scale(frames: np.ndarray, recon: _Reconstruction, config: SfmConfig, source: Path) -> tuple[float, float]:
    """(metres per SfM unit, relative spread) from camera-centre distances of board-frame pairs."""
    board_poses = _board_poses(frames, recon, config.board, config.board_max_frames)  # type: ignore[arg-type]
    centres = {k: geometry.inverse(pose)[:3, 3] for k, pose in board_poses.items()}
    if len(centres) < 2:
        raise SourceError(
            f"{source}: the {config.board[0]}x{config.board[1]} checkerboard was found in {len(centres)} "  # type: ignore[index]
            "registered frames, 2 are needed; check --board COLS ROWS (inner corners) or use --known-distance"
        )
    keys = sorted(centres)
    pairs = [(a, b) for i, a in enumerate(keys) for b in keys[i + 1 :]]
    metric = np.array([np.linalg.norm(centres[a] - centres[b]) for a, b in pairs])
    sfm = np.array([np.linalg.norm(recon.poses[a][:3, 3] - recon.poses[b][:3, 3]) for a, b in pairs])
    usable = sfm >= 0.25 * sfm.max()  # short baselines magnify corner noise
    if sfm.max() < 1e-9:
        raise SourceError(f"{source}: the board frames share one camera centre; the scale is undetermined")
    ratios = metric[usable] / sfm[usable]
    scale = float(np.median(ratios))
    return scale, float(np.std(ratios) / scale)


# --- Running ---------------------------------------------------------------------------------


def _process(path: Path, config: SfmConfig) -> tuple[Episode, VideoSfm, float]:
    frames, indices, fps = read_frames(path, config)
    recon = reconstruct(frames, config, path)
    registered = len(recon.poses)
    if registered < config.min_registered_fraction * len(frames):
        raise SourceError(
            f"{path}: only {registered} of {len(frames)} frames registered (minimum fraction "
            f"{config.min_registered_fraction}); the video needs more texture and overlap between frames: "
            "move slower, use a smaller --every or a larger --overlap"
        )
    spread = None
    if config.known_distance is not None:
        scale, method = _known_distance_scale(recon, config, indices, path), "known-distance"
    elif config.board is not None:
        (scale, spread), method = _board_scale(frames, recon, config, path), "board"
    else:
        scale, method = 1.0, "none"
        log.warning("%s: NO SCALE: translations are in arbitrary SfM units, NOT metres (--allow-unscaled)", path)
    kept, poses, interpolated, dropped = fill_missing_poses(len(frames), recon.poses, config.missing)
    if interpolated or dropped:
        log.warning(
            "%s: %d of %d frames did not register: %d interpolated, %d dropped (--missing %s)",
            path, len(frames) - registered, len(frames), len(interpolated), len(dropped), config.missing.value,
        )  # fmt: skip
    report = VideoSfm(
        source=path,
        total_frames=len(frames),
        registered_frames=registered,
        interpolated=[int(indices[k]) for k in interpolated],
        dropped=[int(indices[k]) for k in dropped],
        scale=scale,
        scale_method=method,
        scale_spread=spread,
        reprojection_error=recon.reprojection_error,
        mean_track_length=recon.mean_track_length,
    )
    times = indices[kept] / fps
    episode = Episode(
        images={"wrist": frames[kept]},
        camera_poses=geometry.scale_translations(poses, scale),
        task=config.output.task or path.stem,
        gripper_labels=np.full(len(kept), GRIPPER_UNLABELLED, dtype=np.int64),
        timestamps=times - times[0],
        info={"name": path.stem, "source": str(path), "missing_frames": config.missing.value, "sfm": report.as_info()},
    )
    return episode, report, fps / config.every


def run_sfm(config: SfmConfig) -> SfmResult:
    """Reconstructs every input, then writes the dataset (nothing is written if any input fails)."""
    start = time.perf_counter()
    if config.output.out.exists() and not config.output.overwrite:
        raise SourceError(f"{config.output.out}: already exists; choose another --out or pass --overwrite")
    processed = [_process(path, config) for path in config.inputs]
    root, _, _ = write_episodes(
        (episode for episode, _, _ in processed),
        max(1, round(processed[0][2])),
        config.output,
        "sfm",
        config,
        {"kind": "sfm-pycolmap", "inputs": [str(p) for p in config.inputs], "missing_frames": config.missing.value},
    )
    return SfmResult([r for _, r, _ in processed], config.missing, time.perf_counter() - start, root)
