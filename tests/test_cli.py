"""The `lmls` command line: help for every command, configs saved, one-line errors."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from lmls.cli import _commands, main
from lmls.envs.metaworld_tasks import TASKS


def run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_overview_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "--help")
    assert code == 0
    for name in (
        "collect",
        "inspect",
        "import official",
        "import frames",
        "import lerobot",
        "train",
        "eval",
    ):
        assert name in out


@pytest.mark.parametrize("name", list(_commands()))
def test_every_command_explains_its_options(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([*name.split(" "), "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert f"lmls {name}" in out
    # Every option has a description: no bare "--flag TYPE" without text.
    assert "(default:" in out or "(required)" in out
    # Help explains; it never reports results (success counts, rates against each other, timings).
    flat = " ".join(out.split())
    quoted = re.findall(r"\b\d+/(?:10|20|50|100|150)\b|\d+% (?:against|vs)|\bmeasured\b|\bprototype\b|\bmin on\b", flat)
    assert not quoted, quoted


def test_unknown_command_and_format_list_the_valid_ones(capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(capsys, "colect")
    assert (
        code == 2
        and "unknown command 'colect'; available: "
        "bench, calibrate, collect, compare, demo, eval, import, inspect, label, pretrain, run, sfm, stop-rule, train"
        in err
    )
    code, _, err = run(capsys, "import", "rosbag")
    assert code == 2 and "unknown import format 'rosbag'; available: official, frames, lerobot" in err
    code, _, err = run(capsys, "train", "data", "--method", "gail")
    assert code == 1 and "unknown method 'gail'; available: lmls, lmls-nodyn, bc, ibc, iql" in err
    code, _, err = run(capsys, "train", "data", "--preset", "fast")
    assert code == 1 and "unknown preset 'fast'; available: paper, cpu" in err


@pytest.mark.parametrize("method", ["lmls", "bc", "ibc", "iql"])
def test_train_help_shows_each_methods_options_and_the_preset(method: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--method", method, "--preset", "cpu", "--help"])
    out = capsys.readouterr().out
    assert exit_info.value.code == 0 and f"method {method} (" in out and "preset cpu (--preset)" in out
    assert ("--negatives" in out) == (method in ("lmls", "ibc")) and ("--expectile" in out) == (method == "iql")
    assert "(default: 2)" in out  # the cpu preset's stride, not the dataclass default of 1


def test_train_takes_the_preset_and_lets_options_override_it(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The preset sets the defaults, flags win over it, and the run's output says which preset it used."""
    from lmls import methods

    seen = []
    monkeypatch.setattr(methods.Method, "train", lambda self, config: seen.append(config) or _Done())
    code, out, _ = run(capsys, "train", str(tmp_path), "--preset", "cpu", "--epochs", "7", "--device", "cpu")
    assert code == 0 and "lmls train: method lmls (" in out and "preset cpu (--preset)" in out
    (config,) = seen
    assert config.optim.epochs == 7 and config.sampler.negatives == 256 and config.loss.temperature == 0.1
    assert config.run.stride == 2 and config.run.encoder.pool_grid == 4 and config.run.goal.value == "later"
    seen.clear()
    code, out, _ = run(capsys, "train", str(tmp_path), "--method", "bc", "--device", "cpu")
    assert code == 0 and "preset cpu (the default without a GPU)" in out
    assert seen[0].method == "bc" and seen[0].optim.epochs == 200 and seen[0].run.mode.value == "frozen"
    seen.clear()
    run(capsys, "train", str(tmp_path), "--preset", "paper", "--device", "cpu")
    assert seen[0].run.mode.value == "finetune" and seen[0].optim.epochs == 500 and seen[0].sampler.negatives == 4096
    seen.clear()
    run(capsys, "train", str(tmp_path), "--method", "lmls-nodyn", "--device", "cpu")
    assert seen[0].method == "lmls" and seen[0].loss.dynamics_weight == 0.0 and seen[0].optim.epochs == 40


def test_help_lists_exactly_the_registered_names(capsys: pytest.CaptureFixture[str]) -> None:
    """Help strings that name choices name the registries' entries, so a new entry cannot be left out."""
    from lmls.control.loading import CONTROLLERS
    from lmls.evaluation.suites import SUITES

    for args, names in ((["eval", "--help"], CONTROLLERS), (["bench", "--help"], SUITES)):
        with pytest.raises(SystemExit):
            main(args)
        out = " ".join(capsys.readouterr().out.replace("│", " ").split())
        missing = [n for n in names if n not in out]
        assert not missing, (args, missing)


def test_a_method_variant_trains_into_its_own_folder(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from lmls import methods

    seen = []
    monkeypatch.setattr(methods.Method, "train", lambda self, config: seen.append(config) or _Done())
    run(capsys, "train", str(tmp_path), "--method", "lmls-nodyn", "--device", "cpu")
    run(capsys, "train", str(tmp_path), "--device", "cpu")
    assert [c.run.folder(c.method) for c in seen] == [Path("runs/lmls-nodyn"), Path("runs/lmls")]


class _Done:
    epochs, metrics, seconds, samples_per_second, checkpoint = 1, {}, 1.0, 1.0, Path("x")


@pytest.mark.parametrize("args", [["--help"], ["train", "--help"], ["eval", "--help"], ["bench", "--help"]])
def test_help_answers_without_importing_torch(args: list[str]) -> None:
    """Help never loads torch, MuJoCo, Meta-World or pycolmap: they come in only when a command runs."""
    probe = (
        "import sys\n"
        "from lmls.cli import main\n"
        "try:\n"
        f"    main({args!r})\n"
        "except SystemExit:\n"
        "    pass\n"
        "heavy = [m for m in ('torch', 'mujoco', 'metaworld', 'pycolmap', 'cv2') if m in sys.modules]\n"
        "print('HEAVY', heavy)\n"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "HEAVY []" in result.stdout


def test_bad_input_is_one_line_without_traceback(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "lmls", "inspect", str(tmp_path / "missing")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 1
    assert result.stderr.strip() == f"lmls: error: {tmp_path / 'missing'}: dataset folder does not exist"
    assert "Traceback" not in result.stderr


def test_unknown_task_is_rejected_before_anything_runs(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, _, err = run(capsys, "collect", "--task", "pusj", "--out", str(tmp_path / "x"))
    assert code == 2
    assert f"unknown task 'pusj'; available: {', '.join(TASKS.names())}" in err
    assert "push, push-carry, push-correct, pick-place, door-open, dial-turn" in err
    assert not (tmp_path / "x").exists()


def test_invalid_value_names_the_field(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, _, err = run(capsys, "collect", "--episodes", "0", "--out", str(tmp_path / "x"))
    assert code == 2 and "episodes must be >= 1, got 0" in err


def test_inspect_prints_summary_and_writes_png_and_config(
    capsys: pytest.CaptureFixture[str], dataset_root: Path, tmp_path: Path
) -> None:
    png = tmp_path / "inspect.png"
    code, out, _ = run(capsys, "inspect", str(dataset_root), "--out", str(png), "--json", "--stride", "2")
    assert code == 0
    summary = json.loads(out)
    assert summary["episodes"] == 3 and summary["stride"] == 2
    assert summary["frames"] == sum((n - 1) // 2 + 1 for n in (12, 15, 18))
    assert summary["step_mm_mean"] > 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    record = json.loads(png.with_suffix(".config.json").read_text())
    assert record["command"] == "inspect" and record["config"]["stride"] == 2


def test_collect_and_import_save_their_config(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = tmp_path / "push"
    code, stdout, _ = run(
        capsys,
        "collect",
        "--episodes",
        "1",
        "--out",
        str(out),
        "--image-size",
        "32",
        "--no-progress",
        "--table-texture",
        "grid",
        "--action-noise",
        "0.1",
    )
    assert code == 0 and "kept 1 episodes" in stdout and "discarded 0" in stdout
    record = json.loads((out / "meta" / "lmls_config.json").read_text())
    assert record["command"] == "collect"
    assert record["config"]["camera"]["table_texture"] == "grid" and record["config"]["action_noise"] == 0.1
    code, _, err = run(capsys, "collect", "--episodes", "1", "--out", str(out), "--image-size", "32")
    assert code == 1 and "already exists" in err and "--overwrite" in err
    code, stdout, _ = run(
        capsys, "import", "lerobot", str(out), "--pose-key", "observation.camera_pose", "--out", str(tmp_path / "copy")
    )
    assert code == 0 and "imported 1 episodes" in stdout
    assert json.loads((tmp_path / "copy" / "meta" / "lmls_config.json").read_text())["command"] == "import lerobot"


def test_inspect_verify_reports_a_truncated_video(capsys: pytest.CaptureFixture[str], dataset_root: Path) -> None:
    video = dataset_root / "videos/observation.images.wrist/chunk-000/file-000.mp4"
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    code, _, err = run(capsys, "inspect", str(dataset_root), "--verify")
    assert code == 1 and "file-000.mp4" in err and ("truncated" in err or "corrupt" in err)
    assert len(err.strip().splitlines()) == 1


def test_inspect_names_a_truncated_data_parquet(capsys: pytest.CaptureFixture[str], dataset_root: Path) -> None:
    data = dataset_root / "data/chunk-000/file-000.parquet"
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    code, _, err = run(capsys, "inspect", str(dataset_root))
    assert code == 1 and "file-000.parquet: cannot read" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_help_reads_each_option_docstring_as_one_paragraph() -> None:
    from tyro import _docstrings

    from lmls.cli import _unwrapped
    from lmls.training.config import SamplerConfig

    # SamplerConfig.episode_negatives wraps over three indented lines in the source
    help_text = _docstrings.get_field_docstring(SamplerConfig, "episode_negatives", ())
    assert "\n" not in help_text and "(hard negatives: what the demonstrator did" in help_text
    assert (
        _unwrapped("One\n    (two) three.\n\n    Next:\n    - a\n      b\n    1. c")
        == "One (two) three.\n\nNext:\n- a b\n1. c"
    )
