"""Fuzzed readers: random byte flips and truncations of every kind of file lmls reads (a data parquet, an mp4, a
pickle read with --trust-pickle, a pose CSV, meta/info.json, a checkpoint's config.json).

The property: each read ends in a clean LmlsError or in a read whose result has the shape it promises, never in
another exception (a traceback for the user).
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lmls.data import schema
from lmls.data.lerobot_format import read_info
from lmls.data.lerobot_reader import LeRobotReader
from lmls.errors import LmlsError
from lmls.models.checkpoint import load_checkpoint_config
from lmls.sources.import_frames import read_pose_csv
from lmls.sources.import_official import ImportOfficialConfig, read_demonstration

from conftest import make_episode, write_dataset

FUZZ = settings(
    # The default run replays the same 40 damages every time, so the suite passes or fails on the code alone; set
    # LMLS_FUZZ_EXAMPLES for a deeper, random search (what it finds becomes a fixed test like the video_path one).
    max_examples=int(os.environ.get("LMLS_FUZZ_EXAMPLES", "40")),
    derandomize="LMLS_FUZZ_EXAMPLES" not in os.environ,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


@st.composite
def damage(draw: st.DrawFn) -> tuple[list[tuple[float, int]], float | None]:
    """Up to 8 bytes set to random values at random places (as fractions of the length), then maybe a truncation."""
    flips = draw(st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)), max_size=8))
    cut = draw(st.one_of(st.none(), st.floats(0, 1, exclude_max=True)))
    return flips, cut


def damaged(data: bytes, how: tuple[list[tuple[float, int]], float | None]) -> bytes:
    flips, cut = how
    out = bytearray(data)
    for where, value in flips:
        out[int(where * len(out))] = value
    return bytes(out if cut is None else out[: int(cut * len(out))])


def read_or_refuse(read: Callable[[], object]) -> object | None:
    """The read's result, or None when it refused the file with an LmlsError; any other exception fails."""
    try:
        return read()
    except LmlsError:
        return None


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("fuzz")
    write_dataset(root / "ds", [make_episode(10, seed=k, size=(16, 16)) for k in range(2)])
    demo = root / "demo_0"
    demo.mkdir()
    image = np.full((8, 8, 3), 90, np.uint8)
    for t in range(3):
        record = {"p": np.array([0.01 * t, 0, 0]), "r": np.array([0.0, 0, 0, 1]), "bgr": image}
        (demo / f"{t}.pkl").write_bytes(pickle.dumps(record))
    lines = ["t,x,y,z,qx,qy,qz,qw"] + [f"{k * 0.1:.1f},{k},0,0,0,0,0,1" for k in range(12)]
    (root / "poses.csv").write_text("\n".join(lines) + "\n")
    config = {"method": "lmls", "model": {"embedding_dim": 8, "action_dim": 3}, "epoch": 1, "config": {}}
    (root / "ckpt").mkdir()
    (root / "ckpt" / "config.json").write_text(json.dumps(config, indent=2))
    (root / "ckpt" / "model.safetensors").write_bytes(b"")
    return root


def dataset_copy(good: Path, where: Path, relative: str, how) -> Path:
    """A copy of the good dataset in `where` with the file at `relative` damaged."""
    root = where / "ds"
    shutil.copytree(good / "ds", root)
    target = next(root.glob(relative))
    target.write_bytes(damaged(target.read_bytes(), how))
    return root


def read_dataset(root: Path) -> tuple:
    """What every command reads of a dataset: its info, its poses, each episode's frames."""
    reader = LeRobotReader(root)
    try:
        poses = reader.column(schema.POSE_KEY)
        frames = [reader.episode_frames(e, reader.video_keys[0]) for e in range(reader.num_episodes)]
    finally:
        reader.close()
    return poses, frames


@pytest.mark.parametrize("damaged_file", ["data/*/*.parquet", "videos/*/*/*.mp4"], ids=["parquet", "mp4"])
@FUZZ
@given(how=damage())
def test_a_damaged_data_file_or_video_is_read_or_refused(good: Path, damaged_file: str, how) -> None:
    with tempfile.TemporaryDirectory() as where:
        root = dataset_copy(good, Path(where), damaged_file, how)
        result = read_or_refuse(lambda: read_dataset(root))
        if result is not None:
            poses, frames = result
            assert poses.shape == (20, 7)
            assert all(f.shape == (10, 16, 16, 3) and f.dtype == np.uint8 for f in frames)


@FUZZ
@given(how=damage())
def test_a_damaged_info_json_is_read_or_refused(good: Path, how) -> None:
    with tempfile.TemporaryDirectory() as where:
        root = dataset_copy(good, Path(where), "meta/info.json", how)
        info = read_or_refuse(lambda: read_info(root))
        assert info is None or isinstance(info, dict)
        result = read_or_refuse(lambda: read_dataset(root))
        if result is not None:
            poses, _ = result
            assert poses.ndim == 2


@pytest.mark.parametrize(
    "template",
    [
        "videos/{video_key}/chunk-{chunk_ind x:03d}/file-{file_index:03d}.mp4",
        "videos/{video_key}/chunk-{chunk_index:03d/file.mp4",
        7,
        "/etc/{video_key}.mp4",
        "../{video_key}/{chunk_index}/{file_index}.mp4",
    ],
)
def test_an_info_json_video_path_that_does_not_format_is_refused_on_open(
    good: Path, template: object, tmp_path: Path
) -> None:
    """Two of these came from the fuzzer: a flipped byte inside a {field} of the template."""
    root = tmp_path / "ds"
    shutil.copytree(good / "ds", root)
    info = json.loads((root / "meta/info.json").read_text())
    info["video_path"] = template
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LmlsError, match="video_path must be a relative path template"):
        LeRobotReader(root)


@FUZZ
@given(how=damage())
def test_a_damaged_pickle_is_read_or_refused(good: Path, how) -> None:
    with tempfile.TemporaryDirectory() as where:
        demo = Path(where) / "demo_0"
        shutil.copytree(good / "demo_0", demo)
        path = demo / "1.pkl"
        path.write_bytes(damaged(path.read_bytes(), how))
        config = ImportOfficialConfig(source=demo, trust_pickle=True)
        episode = read_or_refuse(lambda: read_demonstration(demo, config))
        if episode is not None:
            assert episode.camera_poses.shape == (3, 4, 4) and np.isfinite(episode.camera_poses).all()
            assert episode.images["wrist"].shape == (3, 8, 8, 3)


@FUZZ
@given(how=damage())
def test_a_damaged_pose_csv_is_read_or_refused(good: Path, how) -> None:
    with tempfile.TemporaryDirectory() as where:
        path = Path(where) / "poses.csv"
        path.write_bytes(damaged((good / "poses.csv").read_bytes(), how))
        result = read_or_refuse(lambda: read_pose_csv(path))
        if result is not None:
            times, poses, _ = result
            assert len(times) == len(poses) and poses.shape[1:] == (4, 4)
            assert np.isfinite(poses).all() and (np.diff(times) > 0).all()


@FUZZ
@given(how=damage())
def test_a_damaged_checkpoint_config_is_read_or_refused(good: Path, how) -> None:
    with tempfile.TemporaryDirectory() as where:
        folder = Path(where) / "ckpt"
        shutil.copytree(good / "ckpt", folder)
        path = folder / "config.json"
        path.write_bytes(damaged(path.read_bytes(), how))
        config = read_or_refuse(lambda: load_checkpoint_config(folder))
        assert config is None or isinstance(config["model"], dict)
