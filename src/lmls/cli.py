"""The `lmls` command: thin sub-commands, each a config dataclass and one library call.

Errors on user input print one line and exit non-zero; set LMLS_DEBUG=1 for the
traceback. Every command saves its resolved config next to its output. The
command table names each config by its module, and config modules import no
torch, so `lmls --help` and `lmls <command> --help` answer at once; torch,
MuJoCo and pycolmap load only when a command runs.
"""

from __future__ import annotations

import contextlib
import errno
import importlib
import io
import logging
import os
import re
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from lmls import __version__
from lmls.config_io import save_config
from lmls.errors import LmlsError, UnknownNameError
from lmls.malloc import keep_large_buffers

__all__ = ["main"]

log = logging.getLogger("lmls")


@dataclass(frozen=True)
class Command:
    """A sub-command: its config type (by "module:Class", or the type), what runs it, and a one-line summary."""

    config: str | type
    run: Callable[[Any], None]
    summary: str

    def config_type(self) -> type:
        """The config dataclass, imported now."""
        if isinstance(self.config, type):
            return self.config
        module, name = self.config.split(":")
        return getattr(importlib.import_module(module), name)


# --- collect ---------------------------------------------------------------------------------


def _run_collect(config: Any) -> None:
    from lmls.sources.collect import collect

    result = collect(config)
    print(
        f"kept {result.kept} episodes ({result.frames} frames), discarded {result.discarded} "
        f"failed attempts, {result.seconds:.1f} s ({result.frames_per_second:.1f} frames/s) -> {result.root}"
    )


# --- inspect ---------------------------------------------------------------------------------


@dataclass
class InspectConfig:
    """Print what a dataset holds and write a PNG of frames and camera trajectories."""

    dataset: Annotated[Path, tyro.conf.Positional]
    """Dataset folder (LeRobot v3 layout with camera poses)."""
    out: Path | None = None
    """PNG to write (default: <dataset>-inspect.png beside the dataset)."""
    stride: int = 1
    """Read every stride-th frame (the authors used 5)."""
    episodes: int = 3
    """Episodes whose frames the PNG shows."""
    json: bool = False
    """Print the summary as JSON instead of a table."""
    verify: bool = False
    """Decode every frame of every episode, so a truncated or corrupt video is reported now."""
    rerun: Path | None = None
    """Also write a Rerun recording (.rrd) of every episode: camera poses with frustums and their images, the
    trajectories, action arrows and gripper labels (open it with `rerun FILE.rrd`)."""


def _run_inspect(config: InspectConfig) -> None:
    import json

    from rich.console import Console
    from rich.table import Table

    from lmls.data.dataset import EpisodeDataset
    from lmls.data.inspect import plot_dataset, summarize

    if config.rerun is not None:
        from lmls.data.rerun_views import check_rerun

        check_rerun()
    with EpisodeDataset(config.dataset, stride=config.stride) as ds:
        if config.verify:
            for episode in range(ds.num_episodes):
                ds.reader.episode_frames(episode, ds.camera_key)
        summary = summarize(ds)
        out = config.out or config.dataset.parent / f"{config.dataset.name}-inspect.png"
        plot_dataset(ds, out, episodes=config.episodes)
        if config.rerun is not None:
            from lmls.data.rerun_views import log_dataset

            print(f"wrote {log_dataset(ds, config.rerun)}")
    save_config(out.with_suffix(".config.json"), "inspect", config)
    if config.json:
        print(json.dumps(summary.as_dict(), indent=2))
        return
    table = Table(title=f"{summary.root}", show_header=False)
    for key, value in summary.as_dict().items():
        table.add_row(key, f"{value:.3f}" if isinstance(value, float) else str(value))
    Console().print(table)
    print(f"wrote {out}")


# --- train ---------------------------------------------------------------------------------


def _run_train(config: Any) -> None:
    from lmls.methods import METHODS

    result = METHODS.get(config.method).train(config)
    shown = {k: round(v, 4) for k, v in result.metrics.items() if k.startswith(("val/", "train/loss"))}
    print(
        f"trained {config.method} for {result.epochs} {'steps' if config.method == 'iql' else 'epochs'} in "
        f"{result.seconds:.1f} s ({result.samples_per_second:.0f} samples/s): {shown} -> {result.checkpoint}"
    )


_TRAIN_HELP = (
    "--method {methods} picks the method (each has its own options); --preset {presets} picks the defaults: paper "
    "is the paper's hyper-parameters (every weight trains: a GPU job), cpu the frozen-trunk recipe that the bench "
    "suites and lmls demo run. Options given on the command line override the preset."
)


def _train_help() -> str:
    from lmls.methods import trainable_methods
    from lmls.training.presets import PRESETS

    return _TRAIN_HELP.format(methods="|".join(trainable_methods()), presets="|".join(PRESETS))


def _option(args: list[str], name: str) -> tuple[str | None, list[str]]:
    """The value of `--name X` (or `--name=X`) in `args`, and `args` without it."""
    for i, arg in enumerate(args):
        if arg == f"--{name}" and i + 1 < len(args):
            return args[i + 1], args[:i] + args[i + 2 :]
        if arg.startswith(f"--{name}="):
            return arg.split("=", 1)[1], args[:i] + args[i + 1 :]
    return None, args


def _cuda_present(quick: bool) -> bool:
    """Whether training would run on CUDA; `quick` (for --help) asks the driver, not torch."""
    if quick:
        return os.path.exists("/proc/driver/nvidia/version") and os.environ.get("CUDA_VISIBLE_DEVICES") not in (
            "",
            "-1",
        )
    import torch

    return torch.cuda.is_available()


def _train_config(args: list[str]) -> tuple[type, Any, list[str], str]:
    """`lmls train`'s config type, its defaults (the preset applied) and the remaining arguments, with a line
    saying which method and preset they are. --method and --preset choose them (before tyro parses the rest)."""
    from lmls.methods import METHODS, trainable_methods
    from lmls.training.config import RunConfig
    from lmls.training.presets import PRESETS, apply_preset, set_fields

    method, args = _option(args, "method")
    preset, args = _option(args, "preset")
    method = method or "lmls"
    if method not in trainable_methods():
        raise UnknownNameError("method", method, trainable_methods())
    entry = METHODS.get(method)
    device, _ = _option(args, "device")
    if preset is None:
        cuda = (
            device.startswith("cuda")
            if device and device != "auto"
            else _cuda_present("-h" in args or "--help" in args)
        )
        preset, why = ("paper", "the default with a CUDA device") if cuda else ("cpu", "the default without a GPU")
    else:
        why = "--preset"
    if preset not in PRESETS:
        raise UnknownNameError("preset", preset, list(PRESETS))
    defaults = set_fields(apply_preset(entry.config(run=RunConfig(dataset=tyro.MISSING)), preset), entry.overrides)
    if method != entry.config.method:  # a variant (lmls-nodyn) keeps its runs apart from its method's
        defaults = set_fields(defaults, {"run.out": Path("runs") / method})
    chosen = f"method {method} ({entry.summary}); preset {preset} ({why})"
    return entry.config, defaults, args, chosen


# --- eval ----------------------------------------------------------------------------------


def _run_eval(config: Any) -> None:
    from lmls.evaluation.rollout import evaluate

    result = evaluate(config)
    low, high = result.ci95
    print(
        f"{result.controller} on {config.task} ({config.split.value} starts, {config.goal.value} goals): "
        f"{result.successes}/{result.episodes} solved at the end ({100 * result.rate:.0f}%, 95% CI "
        f"{100 * low:.0f}-{100 * high:.0f}%), {result.successes_any}/{result.episodes} at any step, "
        f"{result.seconds:.0f} s -> {result.out / 'eval_info.json'}"
    )
    if result.held_out is not None:
        row = result.held_out
        print(
            f"held-out demonstrations ({row['held_out_episodes']}): cos(i_t, i_g) rises at {row['cos_rises']:.0%} "
            f"of steps, dips by {row['bump_mean']:.3f} on the way (mean), curve {row['cos_to_goal']}; the "
            f"planner's pick agrees with the demonstrated translation at cosine {row['translation_agreement_mean']:.2f}"
            f" (a random candidate {row['translation_agreement_chance']:.2f})"
        )
        rollout = "; ".join(
            f"{k} steps {v['predicted_cos']:.2f} (i_t's {v['current_cos']:.2f}, sequence rank {v['sequence_rank']:.2f}"
            f", planned first action against the demonstrated one {v['plan_agreement']['sum']:.2f})"
            for k, v in row["rollout"].items()
        )
        print(f"F rolled out along the demonstrated actions, cosine to the real embedding: {rollout}")


def _run_stop_rule(config: Any) -> None:
    from lmls.evaluation.stop_rule import run_stop_rule, sweep_table

    sweep = run_stop_rule(config)
    runs = ", ".join(f"{n} episodes" for n in sweep.episodes)
    print(f"stop tests on {sweep.task}, {len(sweep.episodes)} val evaluations ({runs}), {len(sweep.tests)} tried:")
    for line in sweep_table(sweep):
        print(line)
    if sweep.chosen.never:
        print(f"chosen: no stop ({sweep.reason})")
    else:
        print(f"chosen: {sweep.chosen.options()} ({sweep.reason}); report it on the test starts")
    if sweep.held_out is not None:
        held, n = sweep.held_out, sweep.episodes[0]
        low, high = held["ci95"]
        print(
            f"held out ({held['folds']} folds of the starts, each under the test chosen on the others): "
            f"{', '.join(f'{k}/{n}' for k in held['successes'])} against "
            f"{', '.join(f'{k}/{n}' for k in held['successes_without_stop'])} without a stop, "
            f"{100 * held['difference']:+.1f} points ({100 * low:+.1f} to {100 * high:+.1f})"
        )
    if config.out is not None:
        print(f"-> {config.out}")


# --- pretrain ------------------------------------------------------------------------------


def _run_pretrain(config: Any) -> None:
    from lmls.training.pretrain import pretrain

    result = pretrain(config)
    print(
        f"pre-trained {result.steps} steps in {result.seconds:.0f} s (loss {result.final_loss:.3f}, "
        f"accuracy {result.final_accuracy:.2f}) -> {result.path}; use it with "
        f"`lmls train ... --weights lmls --weights-path {result.path}`"
    )


# --- bench ---------------------------------------------------------------------------------


def _run_compare(config: Any) -> None:
    from lmls.evaluation.bench_compare import compare_folders, comparison_table, plot_comparison, write_comparison

    comparison = compare_folders(config)
    print("\n".join(comparison_table(comparison)))
    if config.out is not None:
        write_comparison(comparison, config, config.out)
        print(f"wrote {config.out}")
    if config.plot is not None:
        plot_comparison(comparison, config.plot)
        print(f"wrote {config.plot}")


def _run_bench(config: Any) -> None:
    from lmls.evaluation.bench import migrate, plan_bench, run_bench

    if config.migrate:
        print(migrate(config))
        return
    if config.plan:
        print(plan_bench(config))
        return
    if config.launcher == "submitit":
        from lmls.evaluation.bench_launcher import launch

        out = launch(config)
    else:
        out = run_bench(config)
    print((out / "tables.md").read_text())
    print(f"wrote {out / 'results.json'}, {out / 'tables.md'}")


# --- demo ----------------------------------------------------------------------------------


def _run_demo(config: Any) -> None:
    from lmls.evaluation.demo import run_demo

    report = run_demo(config)
    print(report.read_text())
    print(f"wrote {report}")


# --- label ---------------------------------------------------------------------------------


def _run_label(config: Any) -> None:
    from lmls.data.label_server import make_labeller_server
    from lmls.data.labels import format_summary, label_dataset

    if not config.interactive:
        changed, summaries = label_dataset(config)
        print(format_summary(summaries))
        if changed:
            print(f"wrote the labels of episodes {', '.join(map(str, changed))} -> {config.dataset}")
        return
    server = make_labeller_server(config.dataset, config.port, config.display_px, config.episode or 0, config.user)
    host, port = server.server_address[:2]
    print(
        f"labelling {config.dataset} at {server.url} (on a remote machine, first "
        f"`ssh -L {port}:{host}:{port} <machine>`); Ctrl-C stops"
    )
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        print("stopped; saved labels are in the dataset")
    finally:
        server.server_close()


# --- run / calibrate -----------------------------------------------------------------------


def _run_run(config: Any) -> None:
    from lmls.robot.loop import run_robot

    result = run_robot(config)
    timing = result.timing
    late = timing.get("setpoint_lateness_p99_ms")
    shown = f", set-point lateness p99 {late:.1f} ms, {timing['setpoint_missed']} missed" if late is not None else ""
    print(
        f"{result.steps} control steps, stopped by {result.stopped_by}, {result.safety_events} safety events"
        f"{shown} -> {result.out / 'run_info.json'}"
    )


def _run_calibrate(config: Any) -> None:
    from lmls.robot.calibration import calibrate

    result, out, notes = calibrate(config)
    for note in notes:
        print(note)
    print(
        f"T_cr by {result.method} from {result.pairs} pairs: target spread {result.residual_mm:.2f} mm, "
        f"{result.residual_deg:.3f} deg (RMS) -> {out}"
    )


# --- sfm -----------------------------------------------------------------------------------


def _run_sfm(config: Any) -> None:
    from lmls.sources.sfm import run_sfm

    result = run_sfm(config)
    for video in result.videos:
        unit = "m" if video.scale_method != "none" else "SfM units (NOT metres: no scale given)"
        spread = f" (spread {100 * video.scale_spread:.1f}%)" if video.scale_spread is not None else ""
        print(
            f"{video.source}: {video.registered_frames}/{video.total_frames} frames registered, "
            f"{len(video.interpolated)} interpolated, {len(video.dropped)} dropped (--missing {result.missing.value}); "
            f"scale by {video.scale_method} {video.scale:.4g}{spread}, translations in {unit}; "
            f"reprojection error {video.reprojection_error:.2f} px"
        )
        if video.dropped or video.interpolated:
            print(f"  dropped frames: {video.dropped}; interpolated frames: {video.interpolated}")
    print(f"structure from motion of {len(result.videos)} videos in {result.seconds:.1f} s -> {result.root}")


# --- registry --------------------------------------------------------------------------------


def _commands() -> dict[str, Command]:
    from lmls.sources.importers import IMPORTERS

    commands = {
        "collect": Command(
            "lmls.sources.collect:CollectConfig",
            _run_collect,
            "record scripted-expert demos of a simulated task from the wrist camera",
        ),
        "inspect": Command(InspectConfig, _run_inspect, "summarise a dataset and plot frames and trajectories"),
        "train": Command(
            "lmls.training.config:LMLSConfig",
            _run_train,
            "train a method (--method: LMLS or a baseline) on a dataset, with the defaults of a --preset",
        ),
        "pretrain": Command(
            "lmls.training.config:PretrainConfig",
            _run_pretrain,
            "pre-train a ResNet-18 trunk with an R3M-style time-contrastive objective",
        ),
        "eval": Command(
            "lmls.evaluation.config:EvalConfig",
            _run_eval,
            "run a controller closed-loop in the simulator; success rate + 95% CI",
        ),
        "stop-rule": Command(
            "lmls.evaluation.stop_rule:StopRuleConfig",
            _run_stop_rule,
            "choose the planner's stop distance on val evaluations, exactly, from their recorded distances",
        ),
        "bench": Command(
            "lmls.evaluation.bench:BenchConfig",
            _run_bench,
            "regenerate the paper's comparisons: a suite of collect, train, evaluate cells",
        ),
        "compare": Command(
            "lmls.evaluation.bench_compare:CompareConfig",
            _run_compare,
            "paired differences between the runs of two bench results folders of one protocol",
        ),
        "demo": Command(
            "lmls.evaluation.demo:DemoConfig", _run_demo, "collect, train, evaluate and report on push (make demo)"
        ),
        "label": Command(
            "lmls.data.labels:LabelConfig",
            _run_label,
            "mark gripper close/open frames of a dataset (web page or frame indices)",
        ),
        "calibrate": Command(
            "lmls.robot.calibration:CalibrateConfig",
            _run_calibrate,
            "hand-eye calibration (AX = XB, OpenCV) from flange poses and board views",
        ),
        "run": Command(
            "lmls.robot.loop:RunConfig",
            _run_run,
            "drive an arm (simulated Panda or a Franka) with a checkpoint, within safety limits",
        ),
        "sfm": Command(
            "lmls.sources.sfm:SfmConfig",
            _run_sfm,
            "camera poses for every frame of a video by structure from motion (pycolmap)",
        ),
    }
    for name in IMPORTERS:
        importer = IMPORTERS.get(name)
        commands[f"import {name}"] = Command(
            f"{importer.module}:CONFIG", lambda config, name=name: IMPORTERS.get(name).run(config), importer.summary
        )
    return commands


# Commands with sub-commands: the group's name -> what one member is called.
_GROUPS = {"import": "format"}

_TYRO_CONFIG = (tyro.conf.OmitArgPrefixes, tyro.conf.EnumChoicesFromValues)


def _unwrapped(helptext: str) -> str:
    """A docstring as one paragraph per blank-line-separated block: each line break within a block becomes a
    space, except before a list item ("- ", "* ", "1. "), which keeps its own line."""
    paragraphs = []
    for block in re.split(r"\n[ \t]*\n", helptext):
        lines = [line.strip() for line in block.splitlines() if line.strip()]
        joined: list[str] = []
        for line in lines:
            if joined and not re.match(r"([-*+]|\d+[.)])\s", line):
                joined[-1] = f"{joined[-1]} {line}"
            else:
                joined.append(line)
        paragraphs.append("\n".join(joined))
    return "\n\n".join(paragraphs).strip()


# tyro joins a field docstring's lines before it strips their indentation, and keeps a break before every line
# that does not start with a letter, so an indented continuation line (every docstring here wraps at 105
# characters) starts a new line in --help. Its joining step is replaced by one that strips the indentation
# first; where tyro has no such step (another version), help stays as tyro writes it.
if hasattr(tyro, "_strings") and hasattr(tyro._strings, "remove_single_line_breaks"):
    tyro._strings.remove_single_line_breaks = _unwrapped


def _print_overview(commands: dict[str, Command]) -> None:
    print(f"lmls {__version__}: goal-image manipulation controllers from demonstration videos\n")
    print("usage: lmls <command> [options]      lmls <command> --help for its options\n")
    print("commands:")
    width = max(len(name) for name in commands)
    for name, command in commands.items():
        print(f"  {name:<{width}}  {command.summary}")


_NO_ROOM = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
"""A full disk, a full quota, a file over the size limit: said in one line, as bad input is."""


def _no_room(err: BaseException) -> str | None:
    """What a write that found no room says (FILE: no space left on device, or the quota's, or the size limit's)
    when `err` or what caused it is one; None for any other error. Libraries that wrap the OS error
    (safetensors, torch.save, pyarrow, PyAV) keep its message, so the message is matched too."""
    seen: set[int] = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, OSError) and err.errno in _NO_ROOM:
            where = f"{err.filename}: " if err.filename else ""
            return f"{where}{os.strerror(err.errno).lower()}"
        for code in _NO_ROOM:
            if os.strerror(code).lower() in str(err).lower():
                return os.strerror(code).lower()
        err = err.__cause__ or err.__context__
    return None


class _ParseError(Exception):
    """tyro's message for a command line it refused, as one line."""


@contextlib.contextmanager
def _parse_errors_on_one_line(enabled: bool) -> Iterator[None]:
    """Turns tyro's boxed error message (and its exit) into a _ParseError of one line; help is left alone."""
    if not enabled:
        yield
        return
    buffer, columns = io.StringIO(), os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100000"  # the box as wide as its text, so no line is wrapped mid-path
    try:
        with contextlib.redirect_stderr(buffer):
            yield
    except SystemExit as exit:
        if exit.code in (0, None):
            raise
        text = buffer.getvalue()
        raise _ParseError(_box_text(text) or text.strip() or f"bad command line (exit {exit.code})") from None
    finally:
        if columns is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = columns
    sys.stderr.write(buffer.getvalue())  # what tyro said without refusing (e.g. a deprecation note)


def _box_text(text: str) -> str:
    """The text of tyro's error message (a rich box on a terminal, indented lines elsewhere): its title and lines,
    without borders, rules or the help hint."""
    parts = []
    for line in text.splitlines():
        inner = line.strip().strip("╭╮╰╯│─ ")
        if set(inner) <= {"-"}:  # a rule (drawn with hyphens where the output is not a terminal)
            continue
        hint = inner.startswith("For full helptext") or (inner.startswith("lmls ") and inner.endswith(" --help"))
        if inner and not hint:
            parts.append(inner)
    if len(parts) > 1:  # the first line is the title
        title = parts.pop(0)
        if not parts[0].lower().startswith(title.lower()):
            parts.insert(0, f"{title}:")
    return " ".join(parts)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `lmls` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("lmls").setLevel(logging.INFO)
    debug = os.environ.get("LMLS_DEBUG", "") not in ("", "0")
    keep_large_buffers()  # a training step's big tensors stay in the heap (LMLS_MALLOC=system keeps glibc's own)
    try:
        commands = _commands()
        if not args or args[0] in ("-h", "--help", "help"):
            _print_overview(commands)
            return 0
        if args[0] == "--version":
            print(__version__)
            return 0
        name = args[0]
        rest = args[1:]
        if name in _GROUPS:
            members = [n.split(" ", 1)[1] for n in commands if n.startswith(f"{name} ")]
            if not rest or rest[0].startswith("-"):
                print(f"usage: lmls {name} <{_GROUPS[name]}> ...   {_GROUPS[name]}s: {', '.join(members)}")
                return 0 if rest and rest[0] in ("-h", "--help") else 2
            if rest[0] not in members:
                print(
                    f"lmls: error: unknown {name} {_GROUPS[name]} {rest[0]!r}; available: {', '.join(members)}",
                    file=sys.stderr,
                )
                return 2
            name, rest = f"{name} {rest[0]}", rest[1:]
        if name not in commands:
            available = sorted({n.split(" ")[0] for n in commands})
            print(f"lmls: error: unknown command {name!r}; available: {', '.join(available)}", file=sys.stderr)
            return 2
        command = commands[name]
        kind, defaults, description = command.config_type(), None, command.summary
        if name == "train":
            kind, defaults, rest, chosen = _train_config(rest)
            description = f"{command.summary}.\n\nThe options below are for {chosen}. {_train_help()}"
            if "-h" not in rest and "--help" not in rest:
                print(f"lmls train: {chosen}")
        try:
            with _parse_errors_on_one_line(enabled="-h" not in rest and "--help" not in rest):
                config = tyro.cli(
                    kind, args=rest, default=defaults, prog=f"lmls {name}", description=description, config=_TYRO_CONFIG
                )
        except LmlsError as err:  # a config's __post_init__ rejected a value
            if debug:
                raise
            print(f"lmls {name}: error: {err}", file=sys.stderr)
            return 2
        except _ParseError as err:  # tyro refused the command line (an unknown option, a bad value, ...)
            print(f"lmls {name}: error: {err}", file=sys.stderr)
            return 2
        command.run(config)
        return 0
    except LmlsError as err:
        if debug:
            raise
        print(f"lmls: error: {err}", file=sys.stderr)
        return 1
    except Exception as err:
        reason = _no_room(err)
        if debug or reason is None:
            raise
        print(
            f"lmls: error: {reason}; what was there before is kept (a half-written output is removed): free some "
            "space and run the command again",
            file=sys.stderr,
        )
        return 1
    except KeyboardInterrupt:
        print("lmls: interrupted", file=sys.stderr)
        return 130
