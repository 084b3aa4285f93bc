"""A corpus of broken inputs for every command: each gets a non-zero exit, one line naming the file or field and
what is wrong, no traceback, and leaves every file as it was.

Each case builds its inputs in a fresh workspace (copies of good inputs made once per module, then damaged), runs
`lmls.cli.main` in this process and compares the workspace's files, byte for byte, before and after.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from lmls import geometry
from lmls.cli import main
from lmls.config_io import flat_config
from lmls.data.config import AugmentConfig
from lmls.models.config import EncoderConfig
from lmls.training.config import LMLSConfig, SamplerConfig
from lmls.training.trainer import train

from conftest import make_episode, write_dataset

FIXTURES = Path(__file__).parent / "fixtures"

Setup = Callable[["Workspace"], list]
CASES: dict[str, tuple[Setup, str]] = {}


def case(name: str, expect: str) -> Callable[[Setup], Setup]:
    """Registers a case: `expect` is a regular expression the error line must match."""

    def register(setup: Setup) -> Setup:
        assert name not in CASES, name
        CASES[name] = (setup, expect)
        return setup

    return register


class Workspace:
    """A case's folder: copies of the module's good inputs, damaged by the case."""

    def __init__(self, root: Path, base: Path) -> None:
        self.root, self.base = root, base
        root.mkdir(parents=True, exist_ok=True)

    def copy(self, name: str) -> Path:
        target = self.root / name
        if not target.exists():
            shutil.copytree(self.base / name, target, symlinks=True)
        return target

    def write(self, name: str, content: str | bytes) -> Path:
        path = self.root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
        return path

    def missing(self, name: str) -> Path:
        return self.root / name


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def edit_json(path: Path, change: Callable[[dict], None]) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def snapshot(root: Path) -> dict[str, str]:
    """Every file and folder under `root`: a digest of each file's bytes, "dir" for each folder."""
    found = {}
    for path in sorted(root.rglob("*")):
        key = str(path.relative_to(root))
        if path.is_symlink():
            found[key] = f"link to {path.readlink()}"
        elif path.is_dir():
            found[key] = "dir"
        else:
            found[key] = hashlib.sha256(path.read_bytes()).hexdigest()
    return found


# --- good inputs, made once -------------------------------------------------------------------------------------


T0 = 1_700_000_000_000  # the first frame's time, ms since the epoch (as phone and T265 recorders name frames)


def bgr_frame(t: int) -> np.ndarray:
    image = np.zeros((24, 32, 3), np.uint8)
    image[..., 0], image[..., 1], image[..., 2] = 200, 10 * t % 250, 30
    return image


def pose_rows(count: int, start_ms: float, step_ms: float) -> str:
    lines = ["t,x,y,z,qx,qy,qz,qw"]
    for k in range(count):
        angle = 0.02 * k
        lines.append(f"{start_ms + k * step_ms},{0.01 * k},0,0.1,0,0,{np.sin(angle / 2)},{np.cos(angle / 2)}")
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("good")
    write_dataset(root / "ds", [make_episode(14, seed=k, size=(32, 32)) for k in range(3)])
    train(
        flat_config(
            LMLSConfig,
            dataset=root / "ds",
            out=root / "run",
            epochs=1,
            batch_size=8,
            views=1,
            candidates=16,
            progress=False,
            cache_dir=root / "cache",
            augment=AugmentConfig(input_size=32),
            sampler=SamplerConfig(negatives=8),
            encoder=EncoderConfig(embedding_dim=8),
        )
    )
    shutil.rmtree(root / "cache")
    frames = root / "frames" / "ep0"
    frames.mkdir(parents=True)
    for k in range(10):
        cv2.imwrite(str(frames / f"{T0 + 33 * k}.png"), bgr_frame(k))
    (frames / "poses.csv").write_text(pose_rows(80, T0 - 50, 5))
    demo = root / "official" / "demo_0"
    demo.mkdir(parents=True)
    for t in range(6):
        pose = geometry.make_transform(np.eye(3), np.array([0.01 * t, 0.0, 0.1]))
        position, quat = geometry.pose_to_position_quat(pose, "xyzw")
        (demo / f"{t}.pkl").write_bytes(pickle.dumps({"p": position, "r": quat, "bgr": bgr_frame(t)}))
    (demo / "gripper.csv").write_text("close_frame\n3\n")
    shutil.copytree(FIXTURES / "lerobot_written", root / "lerobot")
    rng = np.random.default_rng(0)
    pairs = []
    for _ in range(6):
        flange = geometry.make_transform(geometry.quat_to_matrix(rng.normal(size=4), "xyzw"), rng.normal(size=3))
        pairs.append({"flange_pose": flange.tolist(), "target_pose": flange.tolist()})
    (root / "pairs.json").write_text(json.dumps(pairs))
    return root


# --- collect ------------------------------------------------------------------------------------------------------


@case("collect: no episodes", r"episodes must be >= 1, got 0")
def _(w: Workspace) -> list:
    return ["collect", "--episodes", "0", "--out", w.missing("out")]


@case("collect: unknown task", r"unknown task 'pusj'; available: push")
def _(w: Workspace) -> list:
    return ["collect", "--task", "pusj", "--out", w.missing("out")]


@case("collect: an evaluation split's seed", r"seed 1000 .*val")
def _(w: Workspace) -> list:
    return ["collect", "--seed", "1000", "--out", w.missing("out")]


@case("collect: image size zero", r"image_size")
def _(w: Workspace) -> list:
    return ["collect", "--image-size", "0", "--out", w.missing("out")]


@case("collect: no steps", r"max_steps")
def _(w: Workspace) -> list:
    return ["collect", "--max-steps", "0", "--out", w.missing("out")]


@case("collect: field of view out of range", r"fov")
def _(w: Workspace) -> list:
    return ["collect", "--fov", "0", "--out", w.missing("out")]


@case("collect: into an existing dataset", r"ds.*exists.*--overwrite")
def _(w: Workspace) -> list:
    return ["collect", "--episodes", "1", "--out", w.copy("ds")]


@case("collect: out is a file", r"out\.txt.*not a folder|out\.txt.*exists")
def _(w: Workspace) -> list:
    return ["collect", "--episodes", "1", "--out", w.write("out.txt", "x")]


# --- import frames ------------------------------------------------------------------------------------------------


@case("import frames: no such folder", r"nope.*(does not exist|no such)")
def _(w: Workspace) -> list:
    return ["import", "frames", w.missing("nope"), "--out", w.missing("out")]


@case("import frames: no pose CSV", r"poses\.csv.*missing|poses\.csv.*(does not exist|no such)")
def _(w: Workspace) -> list:
    (w.copy("frames") / "ep0" / "poses.csv").unlink()
    return ["import", "frames", w.root / "frames" / "ep0", "--out", w.missing("out")]


@case("import frames: a NaN in the pose CSV", r"poses\.csv: row 3 has NaN")
def _(w: Workspace) -> list:
    path = w.copy("frames") / "ep0" / "poses.csv"
    lines = path.read_text().splitlines()
    lines[3] = f"{T0 - 40},nan,0,0.1,0,0,0,1"
    path.write_text("\n".join(lines) + "\n")
    return ["import", "frames", path.parent, "--out", w.missing("out")]


@case("import frames: a pose CSV without z", r"poses\.csv: no column for z")
def _(w: Workspace) -> list:
    path = w.copy("frames") / "ep0" / "poses.csv"
    path.write_text(f"t,x,y,qx,qy,qz,qw\n{T0},0,0,0,0,0,1\n{T0 + 400},0,0,0,0,0,1\n")
    return ["import", "frames", path.parent, "--out", w.missing("out")]


@case("import frames: a quaternion of norm 1.7", r"poses\.csv: row 2: its quaternion has norm 1\.7")
def _(w: Workspace) -> list:
    path = w.copy("frames") / "ep0" / "poses.csv"
    path.write_text(f"t,x,y,z,qx,qy,qz,qw\n{T0},0,0,0,0,0,0,1\n{T0 + 400},0,0,0,0,0,0,1.7\n")
    return ["import", "frames", path.parent, "--out", w.missing("out")]


@case("import frames: text where a number belongs", r"poses\.csv.*row 2|poses\.csv.*number")
def _(w: Workspace) -> list:
    path = w.copy("frames") / "ep0" / "poses.csv"
    lines = path.read_text().splitlines()
    lines[2] = f"{T0 - 45},zero,0,0.1,0,0,0,1"
    path.write_text("\n".join(lines) + "\n")
    return ["import", "frames", path.parent, "--out", w.missing("out")]


@case("import frames: an empty pose CSV", r"poses\.csv.*(empty|no rows|no pose)")
def _(w: Workspace) -> list:
    path = w.copy("frames") / "ep0" / "poses.csv"
    path.write_text("")
    return ["import", "frames", path.parent, "--out", w.missing("out")]


@case("import frames: poses that miss every frame", r"ep0.*(no frame|within).*--time-unit")
def _(w: Workspace) -> list:
    path = w.copy("frames") / "ep0" / "poses.csv"
    path.write_text(pose_rows(20, T0 + 3_600_000, 5))  # an hour later
    return ["import", "frames", path.parent, "--out", w.missing("out")]


@case("import frames: a folder without images", r"empty.*no folders with images")
def _(w: Workspace) -> list:
    folder = w.root / "empty"
    folder.mkdir()
    (folder / "poses.csv").write_text(pose_rows(5, 0, 5))
    return ["import", "frames", folder, "--out", w.missing("out")]


@case("import frames: an image that is not one", r"066\.png: cannot read image")
def _(w: Workspace) -> list:
    folder = w.copy("frames") / "ep0"
    (folder / f"{T0 + 66}.png").write_bytes(b"this is not a png")
    return ["import", "frames", folder, "--out", w.missing("out")]


@case("import frames: frames without times and no --fps", r"--fps")
def _(w: Workspace) -> list:
    folder = w.copy("frames") / "ep0"
    for k, image in enumerate(sorted(folder.glob("*.png"))):
        image.rename(folder / f"frame_{k:03d}.png")
    return ["import", "frames", folder, "--out", w.missing("out")]


@case("import frames: into an existing dataset", r"ds.*exists.*--overwrite")
def _(w: Workspace) -> list:
    return ["import", "frames", w.copy("frames") / "ep0", "--out", w.copy("ds")]


# --- import official ----------------------------------------------------------------------------------------------


@case("import official: pickles without --trust-pickle", r"--trust-pickle")
def _(w: Workspace) -> list:
    return ["import", "official", w.copy("official"), "--out", w.missing("out")]


@case("import official: a NaN pose", r"2\.pkl: bad pose.*NaN")
def _(w: Workspace) -> list:
    demo = w.copy("official") / "demo_0"
    (demo / "2.pkl").write_bytes(pickle.dumps({"p": [0, 0, np.nan], "r": [0, 0, 0, 1], "bgr": bgr_frame(2)}))
    return ["import", "official", w.root / "official", "--trust-pickle", "--out", w.missing("out")]


@case("import official: a truncated pickle", r"3\.pkl")
def _(w: Workspace) -> list:
    truncate(w.copy("official") / "demo_0" / "3.pkl")
    return ["import", "official", w.root / "official", "--trust-pickle", "--out", w.missing("out")]


@case("import official: a pickle that holds a list", r"1\.pkl.*(dict|record|keys)")
def _(w: Workspace) -> list:
    (w.copy("official") / "demo_0" / "1.pkl").write_bytes(pickle.dumps([1, 2, 3]))
    return ["import", "official", w.root / "official", "--trust-pickle", "--out", w.missing("out")]


@case("import official: a pickle without an image", r"4\.pkl.*(image|bgr|rgb)")
def _(w: Workspace) -> list:
    (w.copy("official") / "demo_0" / "4.pkl").write_bytes(pickle.dumps({"p": [0, 0, 0], "r": [0, 0, 0, 1]}))
    return ["import", "official", w.root / "official", "--trust-pickle", "--out", w.missing("out")]


@case("import official: a gripper CSV that is not a frame number", r"gripper\.csv")
def _(w: Workspace) -> list:
    (w.copy("official") / "demo_0" / "gripper.csv").write_text("close_frame\nsoon\n")
    return ["import", "official", w.root / "official", "--trust-pickle", "--out", w.missing("out")]


@case("import official: a gripper frame past the end", r"gripper\.csv.*(frame 60|past|beyond|only 6)")
def _(w: Workspace) -> list:
    (w.copy("official") / "demo_0" / "gripper.csv").write_text("close_frame\n60\n")
    return ["import", "official", w.root / "official", "--trust-pickle", "--out", w.missing("out")]


@case("import official: a folder without demonstrations", r"empty.*(no demo|no .*pkl|no recordings)")
def _(w: Workspace) -> list:
    (w.root / "empty").mkdir()
    return ["import", "official", w.root / "empty", "--trust-pickle", "--out", w.missing("out")]


@case("import official: no such folder", r"nope.*(does not exist|no such)")
def _(w: Workspace) -> list:
    return ["import", "official", w.missing("nope"), "--trust-pickle", "--out", w.missing("out")]


# --- import umi ---------------------------------------------------------------------------------------------------


def _umi(w: Workspace, zipped: bool = True, **damage: object) -> Path:
    from test_importers import write_umi_buffer

    path = w.root / ("umi.zarr.zip" if zipped else "umi.zarr")
    write_umi_buffer(path, [3, 3], zipped=zipped, **damage)
    return path


@case("import umi: a buffer without the gripper widths", r"umi\.zarr\.zip: no data/robot0_gripper_width")
def _(w: Workspace) -> list:
    return ["import", "umi", _umi(w, drop="robot0_gripper_width"), "--out", w.missing("o")]


@case("import umi: a camera the buffer lacks", r"no data/camera2_rgb in the replay buffer; data/ holds camera0_rgb")
def _(w: Workspace) -> list:
    return ["import", "umi", _umi(w), "--camera", "camera2", "--out", w.missing("o")]


@case("import umi: a truncated zip", r"umi\.zarr\.zip: not a zarr v2 replay buffer \(BadZipFile")
def _(w: Workspace) -> list:
    path = _umi(w)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return ["import", "umi", path, "--out", w.missing("o")]


@case("import umi: a JPEG-XL frame that does not decode", r"data/camera0_rgb frame 4 does not decode")
def _(w: Workspace) -> list:
    path = _umi(w, zipped=False)
    (path / "data" / "camera0_rgb" / "4.0.0.0").write_bytes(b"\xff\x0a not a JPEG-XL codestream")
    return ["import", "umi", path, "--out", w.missing("o")]


@case("import umi: episode ends out of range", r"meta/episode_ends\[1\] is 9: each episode must end after")
def _(w: Workspace) -> list:
    return ["import", "umi", _umi(w, ends=[3, 9]), "--out", w.missing("o")]


@case("import umi: a NaN tip position", r"data/robot0_eef_pos frame 4 is not finite")
def _(w: Workspace) -> list:
    return ["import", "umi", _umi(w, nan_at=4), "--out", w.missing("o")]


@case("import umi: a file that is not a zarr store", r"not\.zarr\.zip: not a zarr v2 replay buffer")
def _(w: Workspace) -> list:
    (w.root / "not.zarr.zip").write_bytes(b"PK not really a zip")
    return ["import", "umi", w.root / "not.zarr.zip", "--out", w.missing("o")]


# --- import lerobot -----------------------------------------------------------------------------------------------


@case("import lerobot: no such camera", r"no camera 'observation\.images\.top'; available: observation\.images\.wrist")
def _(w: Workspace) -> list:
    return ["import", "lerobot", w.copy("lerobot"), "--camera", "observation.images.top", "--out", w.missing("o")]


@case("import lerobot: no such pose column", r"no feature 'observation\.pose'; available: observation\.state")
def _(w: Workspace) -> list:
    return ["import", "lerobot", w.copy("lerobot"), "--pose-key", "observation.pose", "--out", w.missing("o")]


@case("import lerobot: a pose layout wider than the column", r"needs 12")
def _(w: Workspace) -> list:
    return ["import", "lerobot", w.copy("lerobot"), "--pose-layout", "matrix12", "--out", w.missing("o")]


@case("import lerobot: no meta/info.json", r"info\.json.*(missing|not a LeRobot|does not exist)")
def _(w: Workspace) -> list:
    (w.copy("lerobot") / "meta" / "info.json").unlink()
    return ["import", "lerobot", w.root / "lerobot", "--out", w.missing("o")]


@case("import lerobot: info.json is not JSON", r"info\.json.*(JSON|json)")
def _(w: Workspace) -> list:
    w.copy("lerobot")
    w.write("lerobot/meta/info.json", "{ not json")
    return ["import", "lerobot", w.root / "lerobot", "--out", w.missing("o")]


@case("import lerobot: info.json without features", r"info\.json.*features")
def _(w: Workspace) -> list:
    edit_json(w.copy("lerobot") / "meta" / "info.json", lambda d: d.pop("features"))
    return ["import", "lerobot", w.root / "lerobot", "--out", w.missing("o")]


@case("import lerobot: a truncated data parquet", r"file-000\.parquet: cannot read \(ArrowInvalid: Parquet magic bytes")
def _(w: Workspace) -> list:
    truncate(w.copy("lerobot") / "data" / "chunk-000" / "file-000.parquet")
    return ["import", "lerobot", w.root / "lerobot", "--out", w.missing("o")]


@case("import lerobot: an episode that does not exist", r"episode.*(99|out of range|only)")
def _(w: Workspace) -> list:
    return ["import", "lerobot", w.copy("lerobot"), "--episodes", "99", "--out", w.missing("o")]


@case("import lerobot: no such folder", r"nope.*(does not exist|no such)")
def _(w: Workspace) -> list:
    return ["import", "lerobot", w.missing("nope"), "--out", w.missing("o")]


# --- inspect ------------------------------------------------------------------------------------------------------


@case("inspect: no such folder", r"missing: dataset folder does not exist")
def _(w: Workspace) -> list:
    return ["inspect", w.missing("missing")]


@case("inspect: a file, not a folder", r"notes\.txt: not a folder")
def _(w: Workspace) -> list:
    return ["inspect", w.write("notes.txt", "hello")]


@case("inspect: a truncated data parquet", r"file-000\.parquet")
def _(w: Workspace) -> list:
    truncate(w.copy("ds") / "data" / "chunk-000" / "file-000.parquet")
    return ["inspect", w.root / "ds", "--out", w.missing("plot.png")]


@case("inspect: a truncated video, verified", r"\.mp4")
def _(w: Workspace) -> list:
    video = next((w.copy("ds") / "videos").rglob("*.mp4"))
    truncate(video, 0.3)
    return ["inspect", w.root / "ds", "--verify", "--out", w.missing("plot.png")]


@case("inspect: info.json is not JSON", r"info\.json.*(JSON|json)")
def _(w: Workspace) -> list:
    w.copy("ds")
    w.write("ds/meta/info.json", "[1, 2")
    return ["inspect", w.root / "ds", "--out", w.missing("plot.png")]


@case("inspect: info.json without fps", r"info\.json.*fps")
def _(w: Workspace) -> list:
    edit_json(w.copy("ds") / "meta" / "info.json", lambda d: d.pop("fps"))
    return ["inspect", w.root / "ds", "--out", w.missing("plot.png")]


@case("inspect: no episodes table", r"episodes")
def _(w: Workspace) -> list:
    shutil.rmtree(w.copy("ds") / "meta" / "episodes")
    return ["inspect", w.root / "ds", "--out", w.missing("plot.png")]


@case("inspect: stride zero", r"stride must be >= 1")
def _(w: Workspace) -> list:
    return ["inspect", w.copy("ds"), "--stride", "0", "--out", w.missing("plot.png")]


# --- train --------------------------------------------------------------------------------------------------------


def train_args(w: Workspace, *extra: object) -> list:
    return ["train", w.copy("ds"), "--input-size", "32", "--epochs", "1", "--out", w.missing("run"), *extra]


@case("train: no such dataset", r"nope: dataset folder does not exist")
def _(w: Workspace) -> list:
    return ["train", w.missing("nope"), "--out", w.missing("run")]


@case("train: episodes too short for the stride", r"no episode has two frames")
def _(w: Workspace) -> list:
    return train_args(w, "--stride", "50")


@case("train: R3M weights without a file", r"weights.*r3m.*--weights-path")
def _(w: Workspace) -> list:
    return train_args(w, "--weights", "r3m")


@case("train: a weights file that does not exist", r"absent\.pt")
def _(w: Workspace) -> list:
    return train_args(w, "--weights", "r3m", "--weights-path", w.missing("absent.pt"))


@case("train: a weights file of garbage", r"garbage\.pt")
def _(w: Workspace) -> list:
    return train_args(w, "--weights", "r3m", "--weights-path", w.write("garbage.pt", b"\x00\x01 not a checkpoint"))


@case("train: no epochs", r"epochs must be >= 1")
def _(w: Workspace) -> list:
    return train_args(w, "--epochs", "0")


@case("train: a run folder of another method", r"holds a lmls run, not bc")
def _(w: Workspace) -> list:
    return ["train", w.copy("ds"), "--method", "bc", "--input-size", "32", "--out", w.copy("run")]


@case("train: a run folder with other settings", r"holds a run with different .*lr \(saved")
def _(w: Workspace) -> list:
    saved = json.loads((w.base / "run" / "config.json").read_text())["config"]
    args = ["train", w.copy("ds"), "--input-size", "32", "--epochs", "2", "--out", w.copy("run")]
    args += ["--embedding-dim", "8", "--negatives", "8", "--views", "1", "--candidates", "16", "--batch-size", "8"]
    return [*args, "--lr", str(saved["optim"]["lr"] * 10)]


@case("train: IQL on a dataset without simulator state", r"info\.json.*observation\.environment_state")
def _(w: Workspace) -> list:
    write_dataset(w.root / "plain", [make_episode(8, seed=k, size=(32, 32)) for k in range(3)])
    for path in [w.root / "plain"]:
        edit_json(path / "meta" / "info.json", lambda d: d["features"].pop("observation.environment_state"))
    return ["train", w.root / "plain", "--method", "iql", "--steps", "5", "--out", w.missing("run")]


@case("train: a dataset whose camera poses are missing", r"camera_pose|observation\.camera_pose")
def _(w: Workspace) -> list:
    edit_json(w.copy("ds") / "meta" / "info.json", lambda d: d["features"].pop("observation.camera_pose"))
    return train_args(w)


# --- eval ---------------------------------------------------------------------------------------------------------


def eval_args(w: Workspace, checkpoint: Path, *extra: object) -> list:
    return ["eval", checkpoint, "--task", "push", "--episodes", "1", "--out", w.missing("eval"), *extra]


@case("eval: no such checkpoint", r"nope")
def _(w: Workspace) -> list:
    return eval_args(w, w.missing("nope"))


@case("eval: a checkpoint config without its model", r"config\.json.*model")
def _(w: Workspace) -> list:
    last = (w.copy("run") / "checkpoints" / "last").resolve()
    edit_json(last / "config.json", lambda d: d.pop("model"))
    return eval_args(w, w.root / "run")


@case("eval: a checkpoint config that is not JSON", r"config\.json.*(JSON|json)")
def _(w: Workspace) -> list:
    last = (w.copy("run") / "checkpoints" / "last").resolve()
    (last / "config.json").write_text("{")
    return eval_args(w, w.root / "run")


@case("eval: truncated weights", r"model\.safetensors")
def _(w: Workspace) -> list:
    truncate((w.copy("run") / "checkpoints" / "last").resolve() / "model.safetensors")
    return eval_args(w, w.root / "run")


@case("eval: weights that do not match the config", r"(weights|model\.safetensors).*(match|size|shape)")
def _(w: Workspace) -> list:
    last = (w.copy("run") / "checkpoints" / "last").resolve()
    edit_json(last / "config.json", lambda d: d["model"].update(embedding_dim=64))
    return eval_args(w, w.root / "run")


@case("eval: an unknown split", r"invalid choice 'train' for argument '--split'. Expected one of \('val', 'test'\)")
def _(w: Workspace) -> list:
    return eval_args(w, w.copy("run"), "--split", "train")


@case("eval: an unknown goal", r"invalid choice 'photo' for argument '--goal'.*'replica', 'independent', 'perturbed'")
def _(w: Workspace) -> list:
    return eval_args(w, w.copy("run"), "--goal", "photo")


@case("eval: a negative goal offset", r"goal.offset")
def _(w: Workspace) -> list:
    return eval_args(w, w.copy("run"), "--goal", "perturbed", "--goal-offset", "-1", "0")


@case("eval: no episodes", r"episodes, max_steps and workers must be >= 1, got 0")
def _(w: Workspace) -> list:
    return eval_args(w, w.copy("run"), "--episodes", "0")


@case("eval: an unknown task", r"unknown task 'pusj'")
def _(w: Workspace) -> list:
    return ["eval", w.copy("run"), "--task", "pusj", "--out", w.missing("eval")]


# --- bench --------------------------------------------------------------------------------------------------------


@case("bench: an unknown suite", r"unknown suite 'tabel1'.*table1")
def _(w: Workspace) -> list:
    return ["bench", "tabel1", "--out", w.missing("results")]


@case("bench: an unknown method", r"--methods gail: not in suite smoke; its methods are lmls, bc")
def _(w: Workspace) -> list:
    return ["bench", "smoke", "--methods", "gail", "--out", w.missing("results")]


@case("bench: a task outside the suite", r"pusj")
def _(w: Workspace) -> list:
    return ["bench", "smoke", "--tasks", "pusj", "--out", w.missing("results")]


@case("bench: an unknown stop rule", r"invalid choice 'sometimes' for argument '--stop-rule'.*'none', 'val'")
def _(w: Workspace) -> list:
    return ["bench", "smoke", "--stop-rule", "sometimes", "--out", w.missing("results")]


@case("stop-rule: a test-split evaluation", r"eval_info\.json: an evaluation on the 'test' starts.*val starts only")
def _(w: Workspace) -> list:
    info = {"task": "push", "split": "test", "records": [{"distance_trace": [-0.5], "solved_trace": [False]}]}
    w.write("eval/eval_info.json", json.dumps(info))
    return ["stop-rule", w.root / "eval"]


@case("stop-rule: not an evaluation folder", r"nope: no eval_info\.json")
def _(w: Workspace) -> list:
    return ["stop-rule", w.missing("nope")]


@case("bench: a goal offset out of range", r"goal.offset")
def _(w: Workspace) -> list:
    return ["bench", "smoke", "--goal", "perturbed", "--goal-offset", "-2", "0", "--out", w.missing("results")]


@case("bench: a results folder of another protocol", r"results.*(protocol|--migrate)")
def _(w: Workspace) -> list:
    folder = w.root / "results"
    folder.mkdir()
    (folder / "bench_config.json").write_text(json.dumps({"suite": "smoke", "protocol_version": 1, "config": {}}))
    return ["bench", "smoke", "--out", folder]


@case("bench: a results folder whose config is not JSON", r"bench_config\.json")
def _(w: Workspace) -> list:
    w.write("results/bench_config.json", "{ half")
    return ["bench", "smoke", "--out", w.root / "results"]


# --- label --------------------------------------------------------------------------------------------------------


@case("label: no such dataset", r"nope: dataset folder does not exist")
def _(w: Workspace) -> list:
    return ["label", w.missing("nope"), "--closed", "0:3"]


@case("label: an episode that does not exist", r"episode 9")
def _(w: Workspace) -> list:
    return ["label", w.copy("ds"), "--closed", "9:3"]


@case("label: a frame past the episode's end", r"(frame|close|range).*(40|past|beyond|14 frames)")
def _(w: Workspace) -> list:
    return ["label", w.copy("ds"), "--closed", "0:40"]


@case("label: a range that is not one", r"'0:x'")
def _(w: Workspace) -> list:
    return ["label", w.copy("ds"), "--closed", "0:x"]


@case("label: a gripper CSV that does not exist", r"absent\.csv")
def _(w: Workspace) -> list:
    return ["label", w.copy("ds"), "--from-csv", f"0:{w.missing('absent.csv')}"]


@case("label: a gripper CSV without a frame", r"bad\.csv")
def _(w: Workspace) -> list:
    bad = w.write("bad.csv", "close_frame\nnever\n")
    return ["label", w.copy("ds"), "--from-csv", f"0:{bad}"]


# --- sfm ----------------------------------------------------------------------------------------------------------


@case("sfm: no such video", r"nope\.mp4: no such file or folder")
def _(w: Workspace) -> list:
    return ["sfm", w.missing("nope.mp4"), "--allow-unscaled", "--out", w.missing("out")]


@case("sfm: no scale", r"--known-distance I J METRES")
def _(w: Workspace) -> list:
    return ["sfm", w.missing("video.mp4"), "--out", w.missing("out")]


@case("sfm: a video file that is not one", r"fake\.mp4")
def _(w: Workspace) -> list:
    return ["sfm", w.write("fake.mp4", b"not a video at all"), "--allow-unscaled", "--out", w.missing("out")]


@case("sfm: too few frames", r"folder.*(frames|images).*at least 8")
def _(w: Workspace) -> list:
    folder = w.root / "folder"
    folder.mkdir()
    for k in range(3):
        cv2.imwrite(str(folder / f"frame{k}.png"), bgr_frame(k))
    return ["sfm", folder, "--allow-unscaled", "--out", w.missing("out")]


# --- calibrate ----------------------------------------------------------------------------------------------------


@case("calibrate: no such pairs file", r"absent\.json: no such file or folder")
def _(w: Workspace) -> list:
    return ["calibrate", w.missing("absent.json")]


@case("calibrate: pairs that are not JSON", r"pairs\.json.*(JSON|json)")
def _(w: Workspace) -> list:
    return ["calibrate", w.write("pairs.json", "[{")]


@case("calibrate: a pose that is not 4 x 4", r"pairs\.json.*(4 x 4|4x4|shape)")
def _(w: Workspace) -> list:
    pairs = json.loads((w.base / "pairs.json").read_text())
    pairs[2]["flange_pose"] = [[1, 0, 0], [0, 1, 0]]
    return ["calibrate", w.write("pairs.json", json.dumps(pairs))]


@case("calibrate: too few pairs", r"at least 3")
def _(w: Workspace) -> list:
    pairs = json.loads((w.base / "pairs.json").read_text())[:2]
    return ["calibrate", w.write("pairs.json", json.dumps(pairs))]


@case("calibrate: a board folder without intrinsics", r"intrinsics")
def _(w: Workspace) -> list:
    folder = w.root / "board"
    folder.mkdir()
    cv2.imwrite(str(folder / "0.png"), bgr_frame(0))
    (folder / "poses.json").write_text(json.dumps([{"image": "0.png", "flange_pose": np.eye(4).tolist()}]))
    return ["calibrate", folder]


# --- run ----------------------------------------------------------------------------------------------------------


@case("run: no such checkpoint", r"nope")
def _(w: Workspace) -> list:
    return ["run", w.missing("nope"), "--no-realtime", "--out", w.missing("out")]


@case("run: a goal image that does not exist", r"goal\.png: no such goal image")
def _(w: Workspace) -> list:
    return ["run", w.copy("run"), "--goal", w.missing("goal.png"), "--no-realtime", "--out", w.missing("out")]


@case("run: a goal image that is not one", r"goal\.png: cannot read the goal image")
def _(w: Workspace) -> list:
    goal = w.write("goal.png", b"no pixels here")
    return ["run", w.copy("run"), "--goal", goal, "--no-realtime", "--out", w.missing("out")]


@case("run: a workspace with min above max", r"workspace_min \[0\.5, 0\.5, 0\.5\] must be below workspace_max")
def _(w: Workspace) -> list:
    args = ["run", w.copy("run"), "--no-realtime", "--out", w.missing("out")]
    return [*args, "--workspace-min", "0.5", "0.5", "0.5", "--workspace-max", "0", "0", "0"]


@case("run: an unknown robot", r"robot 'ur5'")
def _(w: Workspace) -> list:
    return ["run", w.copy("run"), "--robot", "ur5", "--no-realtime", "--out", w.missing("out")]


@case("run: a hand-eye file that is not JSON", r"he\.json")
def _(w: Workspace) -> list:
    hand_eye = w.write("he.json", "{")
    return ["run", w.copy("run"), "--hand-eye", hand_eye, "--no-realtime", "--out", w.missing("out")]


@case("run: a Franka without its address", r"robot.host|--robot-host")
def _(w: Workspace) -> list:
    return ["run", w.copy("run"), "--robot", "franka", "--no-realtime", "--out", w.missing("out")]


# --- pretrain -----------------------------------------------------------------------------------------------------


@case("pretrain: no such dataset", r"nope: dataset folder does not exist")
def _(w: Workspace) -> list:
    return ["pretrain", w.missing("nope"), "--out", w.missing("trunk")]


@case("pretrain: no steps", r"steps")
def _(w: Workspace) -> list:
    return ["pretrain", w.copy("ds"), "--steps", "0", "--out", w.missing("trunk")]


@case("pretrain: initial weights that do not exist", r"absent\.pt")
def _(w: Workspace) -> list:
    return ["pretrain", w.copy("ds"), "--init", "r3m", "--init-path", w.missing("absent.pt"), "--out", w.missing("t")]


# --- the test -----------------------------------------------------------------------------------------------------


def test_the_corpus_covers_every_command() -> None:
    commands = {name.split(":")[0] for name in CASES}
    assert commands == {
        "collect", "import frames", "import official", "import lerobot", "import umi", "inspect", "train", "eval",
        "bench", "label", "sfm", "calibrate", "run", "pretrain", "stop-rule",
    }  # fmt: skip
    assert len(CASES) >= 60


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_gets_one_line_and_changes_nothing(
    name: str, base: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("LMLS_DEBUG", raising=False)
    setup, expect = CASES[name]
    argv = [str(arg) for arg in setup(Workspace(tmp_path / "ws", base))]
    before = snapshot(tmp_path)
    capsys.readouterr()
    code = main(argv)
    _, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert code != 0, f"exit 0 for {argv}"
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert re.search(expect, lines[0]), lines[0]
    assert snapshot(tmp_path) == before
