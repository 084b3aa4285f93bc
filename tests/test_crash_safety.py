"""Crash safety: every command that writes, killed with SIGKILL at random points while it writes, leaves the old
state or the complete new one, which opens, validates and resumes; a write that runs out of disk space leaves the
old state and says so in one line.

Each command is first run whole, watching its output folder, to find when it starts writing and when it ends; it
is then run again and killed at points drawn at random (a fixed seed, so a failure can be repeated) inside that
window. A kill point is counted from the moment the killed run itself first writes, not from its start, so a run
whose work before writing goes faster than the measured one is still killed while it writes. These are real
processes (`python -m lmls ...`), so the tests are slow.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import load_file

from lmls.cli import main
from lmls.data.dataset import EpisodeDataset
from lmls.data.labels import read_labels
from lmls.models.checkpoint import load_checkpoint

from conftest import make_episode, write_dataset

pytestmark = pytest.mark.slow

KILLS = 3  # kill points per command
RNG = np.random.default_rng(35)


def lmls(*args: object) -> list[str]:
    return [sys.executable, "-m", "lmls", *map(str, args)]


def _listing(folder: Path) -> dict[str, int]:
    """Every path below `folder` with its size; what the watched process removes while it is read is left out
    (os.walk skips a folder that vanished, where rglob raises)."""
    listing = {}
    for root, folders, files in os.walk(folder):
        for name in (*folders, *files):
            path = Path(root) / name
            try:
                listing[str(path)] = path.stat().st_size
            except FileNotFoundError:
                continue
    return listing


def write_window(argv: list[str], watch: Path) -> tuple[float, float]:
    """Runs `argv` whole: (seconds from its start to its first change under `watch`, seconds to its end)."""
    before = _listing(watch)
    started = time.perf_counter()
    process = subprocess.Popen(list(map(str, argv)), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_env())
    first = None
    while process.poll() is None:
        if first is None and _listing(watch) != before:
            first = time.perf_counter() - started
        time.sleep(0.005)
    end = time.perf_counter() - started
    assert process.returncode == 0, process.stderr.read().decode()[-2000:]
    return (first if first is not None else 0.0), end


def killed_at(argv: list[str], seconds: float, watch: Path | None = None) -> int | None:
    """Runs `argv` and sends SIGKILL `seconds` after its start, or, with `watch`, `seconds` after its first change
    under `watch`; its exit code if it ended first, else None."""
    before = _listing(watch) if watch is not None else None
    process = subprocess.Popen(list(map(str, argv)), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env())
    try:
        if watch is not None:
            while process.poll() is None and _listing(watch) == before:
                time.sleep(0.005)
        process.wait(timeout=seconds)
        return process.returncode
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGKILL)
        process.wait()
        return None


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    env["LMLS_DEBUG"] = ""
    return env


def kill_points(window: tuple[float, float]) -> list[float]:
    """KILLS delays after the first write, drawn inside the measured write window."""
    first, end = window
    return sorted((end - first) * float(f) for f in RNG.uniform(0.05, 0.95, KILLS))


def check_kills(argv: list[str], watch: Path, check: Callable[[int | None], None], reset: Callable[[], None]) -> None:
    """Kills `argv` at KILLS random points of its write window; after each, `check(exit code or None)` judges
    what was left, and `reset()` puts the inputs back as they were before the run."""
    window = write_window(argv, watch)
    reset()
    codes = []
    for point in kill_points(window):
        codes.append(killed_at(argv, point, watch))
        try:
            check(codes[-1])
        except AssertionError as err:
            raise AssertionError(f"killed {point:.2f} s after its first write ({window=}): {err}") from None
        reset()
    assert None in codes, f"no kill landed before the command ended ({window=}, exit codes {codes})"


def verified(root: Path) -> bool:
    """`lmls inspect ROOT --verify` (every frame decoded) passes."""
    return main(["inspect", str(root), "--verify", "--out", str(root.parent / "inspect.png")]) == 0


def no_leftovers(folder: Path) -> None:
    """No staging sibling is left beside `folder` by a process that is gone, once the next write has run."""
    left = [p.name for p in folder.parent.glob(f".{folder.name}.*")]
    assert not left, left


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(
        tmp_path_factory.mktemp("crash") / "ds", [make_episode(24, seed=k, size=(32, 32)) for k in range(4)]
    )


# --- collect and import: a dataset replaced with --overwrite ---------------------------------------------------


def test_collect_killed_while_overwriting_leaves_the_old_or_the_new_dataset(tmp_path: Path, dataset: Path) -> None:
    out = tmp_path / "out"
    argv = lmls("collect", "--task", "push", "--episodes", "3", "--image-size", "32", "--max-steps", "30")
    argv += ["--keep-failures", "--overwrite", "--no-progress", "--out", out]

    def reset() -> None:
        shutil.rmtree(out, ignore_errors=True)
        shutil.copytree(dataset, out)

    def check(code: int | None) -> None:
        assert verified(out), "the dataset at --out does not verify"
        episodes = EpisodeDataset(out).num_episodes
        assert episodes in (4, 3), episodes  # the old dataset (4 episodes) or the new one (3)
        assert code in (None, 0)

    reset()
    check_kills(argv, tmp_path, check, reset)
    assert killed_at(argv, 600) == 0 and EpisodeDataset(out).num_episodes == 3  # and it runs again whole
    no_leftovers(out)


def test_import_killed_while_overwriting_leaves_the_old_or_the_new_dataset(tmp_path: Path, dataset: Path) -> None:
    out = tmp_path / "out"
    argv = lmls("import", "lerobot", dataset, "--pose-key", "observation.camera_pose", "--episodes", "0", "2")
    argv += ["--overwrite", "--out", out]

    def reset() -> None:
        shutil.rmtree(out, ignore_errors=True)
        write_dataset(out, [make_episode(10, seed=9, size=(32, 32))])

    def check(code: int | None) -> None:
        assert verified(out)
        assert EpisodeDataset(out).num_episodes in (1, 2)  # the old dataset (1 episode) or the new one (2)

    reset()
    check_kills(argv, tmp_path, check, reset)


# --- label: a dataset's labels rewritten in place --------------------------------------------------------------


def test_label_killed_while_writing_leaves_the_old_or_the_new_labels(tmp_path: Path, dataset: Path) -> None:
    root = tmp_path / "ds"
    argv = lmls("label", root, "--closed", "0:3", "1:5:20", "2", "3:0:1")
    old = read_labels(dataset)

    def reset() -> None:
        shutil.rmtree(root, ignore_errors=True)
        shutil.copytree(dataset, root)

    reset()
    assert main(["label", str(root), "--closed", "0:3", "1:5:20", "2", "3:0:1"]) == 0
    new = read_labels(root)
    reset()

    def check(code: int | None) -> None:
        assert verified(root)
        labels = read_labels(root)
        same = [all(np.array_equal(a, b) for a, b in zip(labels, version, strict=True)) for version in (old, new)]
        assert any(same), "the labels are neither the old ones nor the new ones"

    check_kills(argv, tmp_path, check, reset)


# --- train: a run killed mid-training resumes to the uninterrupted weights ---------------------------------------


def train_argv(dataset: Path, out: Path, method: str = "lmls") -> list[str]:
    """A small training run; its caches beside `out`, so every run (and its resumption) decodes and encodes the
    same work as the first."""
    argv = lmls("train", dataset, "--method", method, "--epochs", "8", "--input-size", "32", "--batch-size", "8")
    argv += ["--views", "1", "--candidates", "16", "--device", "cpu", "--no-progress", "--out", out]
    argv += ["--cache-dir", out.parent / f"{out.name}-cache"]
    return [*argv, "--embedding-dim", "8", "--negatives", "8"] if method == "lmls" else argv


@pytest.mark.parametrize("method", ["lmls", "bc"])
def test_train_killed_anywhere_resumes_to_the_uninterrupted_weights(tmp_path: Path, dataset: Path, method) -> None:
    straight = tmp_path / "straight"
    window = write_window(train_argv(dataset, straight, method), tmp_path)
    final = load_file(straight / "checkpoints" / "last" / "model.safetensors")
    landed = 0
    for k, point in enumerate(kill_points(window)):
        out = tmp_path / f"killed-{k}"
        landed += killed_at(train_argv(dataset, out, method), point, tmp_path) is None  # a faster run may end before
        if (out / "checkpoints" / "last").exists() and method == "lmls":
            load_checkpoint(out)  # what was left loads
        assert killed_at(train_argv(dataset, out, method), 600) == 0, (
            f"the run killed {point:.2f} s into its writes did not resume"
        )
        resumed = load_file(out / "checkpoints" / "last" / "model.safetensors")
        assert resumed.keys() == final.keys()
        for key in final:
            assert np.array_equal(resumed[key].numpy(), final[key].numpy()), (point, key)
        lines = (out / "metrics.jsonl").read_text().splitlines()
        assert [json.loads(line)["epoch"] for line in lines] == list(range(1, 9)), point  # each epoch once
        no_leftovers(out / "checkpoints" / "epoch-0008")
    assert landed, f"no kill landed before the run ended ({window=})"


# --- eval, pretrain, calibrate: an output written whole or not at all ---------------------------------------------


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory, dataset: Path) -> Path:
    run = tmp_path_factory.mktemp("ckpt") / "run"
    argv = train_argv(dataset, run)
    argv[argv.index("--epochs") + 1] = "1"
    subprocess.run(argv, check=True, capture_output=True, env=_env())
    return run


def test_eval_killed_leaves_no_evaluation_or_a_whole_one(tmp_path: Path, checkpoint: Path) -> None:
    out = tmp_path / "eval"
    argv = lmls("eval", checkpoint, "--task", "push", "--episodes", "3", "--max-steps", "6", "--videos", "1")
    argv += ["--workers", "1", "--no-progress", "--out", out]

    def check(code: int | None) -> None:
        if out.exists():
            info = json.loads((out / "eval_info.json").read_text())
            assert info["episodes"] == 3 and len(info["records"]) == 3
        else:
            assert code is None

    check_kills(argv, tmp_path, check, lambda: shutil.rmtree(out, ignore_errors=True))
    assert killed_at(argv, 600) == 0 and (out / "eval_info.json").is_file()
    no_leftovers(out)


def test_pretrain_killed_leaves_no_trunk_or_a_whole_one(tmp_path: Path, dataset: Path) -> None:
    out = tmp_path / "trunk"
    argv = lmls("pretrain", dataset, "--steps", "30", "--batch-size", "4", "--input-size", "32", "--window", "2")
    argv += ["--device", "cpu", "--no-progress", "--cache-dir", tmp_path / "cache", "--out", out]

    def reset() -> None:  # the frame cache too, so that every run does the same work as the first
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(tmp_path / "cache", ignore_errors=True)

    def check(code: int | None) -> None:
        if out.exists():
            state = load_file(out / "trunk.safetensors")
            assert "trunk.conv1.weight" in state and json.loads((out / "config.json").read_text())["final"]
        else:
            assert code is None

    check_kills(argv, tmp_path, check, reset)


def test_calibrate_killed_leaves_the_old_result_or_the_new_one(tmp_path: Path) -> None:
    from test_robot import _synthetic_pairs

    flange, target, truth = _synthetic_pairs(np.random.default_rng(4), 8, 0.0, 0.0)
    pairs = tmp_path / "pairs.json"
    records = [{"flange_pose": g.tolist(), "target_pose": c.tolist()} for g, c in zip(flange, target, strict=True)]
    pairs.write_text(json.dumps(records))
    out = tmp_path / "he.json"
    old = json.dumps({"transform_flange_to_camera": np.eye(4).tolist()})

    def check(code: int | None) -> None:
        text = out.read_text()
        assert text == old or np.allclose(json.loads(text)["transform_flange_to_camera"], truth, atol=1e-6)

    check_kills(lmls("calibrate", pairs, "--out", out), tmp_path, check, lambda: out.write_text(old))


def test_sfm_killed_while_overwriting_leaves_the_old_or_the_new_dataset(tmp_path: Path) -> None:
    from test_sfm import render_orbit, write_video

    frames, truth = render_orbit(tmp_path / "scene", 24)
    video = write_video(tmp_path / "orbit.mp4", frames)
    metres = float(np.linalg.norm(truth[0, :3, 3] - truth[23, :3, 3]))
    out = tmp_path / "out"
    argv = lmls("sfm", video, "--known-distance", 0, 23, metres, "--max-features", 1024, "--overlap", 5)
    argv += ["--no-use-upsampled-octave", "--threads", 2, "--overwrite", "--out", out]

    def reset() -> None:
        shutil.rmtree(out, ignore_errors=True)
        write_dataset(out, [make_episode(10, seed=9, size=(32, 32))])

    def check(code: int | None) -> None:
        assert verified(out)
        assert EpisodeDataset(out).episode_length(0) in (10, 24)  # the old dataset or the new one

    reset()
    check_kills(argv, tmp_path, check, reset)


def test_bench_killed_anywhere_resumes_to_the_uninterrupted_results(tmp_path: Path) -> None:
    """The smoke suite's LMLS and BC push cells, killed at random points and rerun after each kill, end with the
    results of a run never interrupted (the same counts on the same starts)."""

    def argv(name: str) -> list[str]:
        return lmls("bench", "smoke", "--tasks", "push", "--methods", "lmls", "bc", "--no-progress",
                    "--out", tmp_path / name / "results", "--work", tmp_path / name / "work")  # fmt: skip

    def outcomes(name: str) -> list[tuple]:
        record = json.loads((tmp_path / name / "results" / "results.json").read_text())
        return sorted((r["method"], r["seed"], tuple(r["outcomes_end"])) for r in record["runs"])

    window = write_window(argv("straight"), tmp_path)
    killed = 0
    for point in kill_points(window):
        killed += killed_at(argv("killed"), point, tmp_path) is None
        results = tmp_path / "killed" / "results" / "results.json"
        if results.exists():
            json.loads(results.read_text())  # whatever is there is whole
    assert killed, "no kill landed before the bench ended"
    assert killed_at(argv("killed"), 900) == 0
    assert outcomes("killed") == outcomes("straight")
    no_leftovers(tmp_path / "killed" / "results" / "results.json")


# --- a full disk --------------------------------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path: Path):
    """A 256 MiB tmpfs (mounting needs root, as CI's machine has); its mount point."""
    folder = tmp_path / "disk"
    folder.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256m", "tmpfs", str(folder)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({mounted.stderr.decode().strip()}); needs root")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)


def fill(disk: Path, leave: int = 0) -> None:
    """Fills `disk` but `leave` bytes."""
    free = shutil.disk_usage(disk).free
    with open(disk / "filler", "wb") as handle:
        try:
            handle.write(b"\0" * max(free - leave, 0))
        except OSError as err:
            assert err.errno == errno.ENOSPC


def one_line_no_room(result: subprocess.CompletedProcess) -> None:
    stderr = result.stderr.decode()
    lines = [line for line in stderr.splitlines() if line.startswith("lmls")]  # progress and log lines aside
    assert result.returncode == 1 and "Traceback" not in stderr, stderr[-2000:]
    assert len(lines) == 1 and "no space left on device; what was there before is kept" in lines[0], lines


def test_a_full_disk_leaves_the_old_dataset_checkpoint_labels_and_evaluation(small_disk: Path, dataset: Path) -> None:
    root = small_disk / "ds"
    shutil.copytree(dataset, root)
    run = small_disk / "run"
    argv = train_argv(root, run)
    argv[argv.index("--epochs") + 1] = "1"
    subprocess.run(argv, check=True, capture_output=True, env=_env())
    before = load_file(run / "checkpoints" / "last" / "model.safetensors")
    old_labels = read_labels(root)
    fill(small_disk)

    argv[argv.index("--epochs") + 1] = "2"  # a resumed run whose next checkpoint has no room
    one_line_no_room(subprocess.run(argv, capture_output=True, env=_env()))
    after = load_file(run / "checkpoints" / "last" / "model.safetensors")
    assert all(np.array_equal(before[k].numpy(), after[k].numpy()) for k in before)
    no_leftovers(run / "checkpoints" / "epoch-0002")

    one_line_no_room(subprocess.run(lmls("label", root, "--closed", "0:2"), capture_output=True, env=_env()))
    assert all(np.array_equal(a, b) for a, b in zip(read_labels(root), old_labels, strict=True))
    no_leftovers(root)

    collect = lmls("collect", "--episodes", "1", "--image-size", "32", "--max-steps", "10", "--keep-failures")
    one_line_no_room(subprocess.run([*collect, "--overwrite", "--out", root], capture_output=True, env=_env()))
    assert EpisodeDataset(root).num_episodes == 4
    no_leftovers(root)

    evaluate = lmls("eval", run, "--task", "push", "--episodes", "1", "--max-steps", "4", "--out", small_disk / "e")
    one_line_no_room(subprocess.run(evaluate, capture_output=True, env=_env()))
    assert not (small_disk / "e").exists()
    no_leftovers(small_disk / "e")
