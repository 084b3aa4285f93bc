"""`lmls compare`: paired differences between the runs of two bench results folders.

A bench folder compares its own methods (`tables.md`'s paired comparisons). Two folders made with other
recipes on the same protocol, e.g. `lmls bench table1` and `lmls bench table1 --stop-rule val --out
results/table1-stop`, hold runs evaluated on the same starts with the same goal images, so their methods can
be compared paired too: LMLS with a stop test against BC, IBC and IQL without one, or LMLS with against
without. The folders must agree on everything that fixes the starts, the goals and the success test
(`PROTOCOL_KEYS`); a pair that does not is refused with the settings that differ. The settings in which
their recipes differ (data, trunk, budgets, stop rule, planner) are listed beside the result.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from lmls.atomic import write_text
from lmls.config_io import read_json
from lmls.errors import ConfigError
from lmls.evaluation.statistics import paired_difference, verdict

__all__ = [
    "PROTOCOL_KEYS",
    "CompareConfig",
    "Comparison",
    "compare_folders",
    "compare_runs",
    "comparison_table",
    "plot_comparison",
    "write_comparison",
]

PROTOCOL_KEYS = (
    *("protocol_version", "split", "goal", "goal_offset", "episodes", "max_steps", "push_task", "tilt"),
    *("task_revisions", "evaluation.executor", "evaluation.substeps", "evaluation.tolerance"),
    *("evaluation.gripper_steps", "evaluation.oracle_gripper"),
)
"""bench_config.json settings two folders must share to be compared paired: the starts (split), the goal
images, the episodes and their step limit, the tasks and their experts, and how actions are executed."""


@dataclass
class CompareConfig:
    """Paired differences of success_end between a method in one bench results folder and methods in another."""

    ours: Annotated[Path, tyro.conf.Positional]
    """Results folder (lmls bench --out) holding the method compared."""
    theirs: Annotated[Path, tyro.conf.Positional]
    """Results folder holding the methods it is compared against (the same folder compares within it)."""
    method: str = "lmls"
    """The method of `ours` compared (lmls, bc, ibc, iql, random, ...)."""
    versus: tuple[str, ...] = ()
    """Methods of `theirs` it is compared against (default: every method there, and `method` itself
    where the folders are two)."""
    out: Path | None = None
    """Write the comparison (both folders, the settings that differ, every difference) to this JSON file."""
    plot: Path | None = None
    """Draw the compared methods' success per task (each with its interval, its seeds and the paper's rate) to
    this PNG file."""


@dataclass
class Comparison:
    """What `compare_folders` found."""

    folders: tuple[Path, Path]
    recipe_differences: dict[str, tuple[Any, Any]]
    """Settings (bench_config.json keys) other than the protocol's in which the two folders differ."""
    rows: list[dict] = field(default_factory=list)
    aggregates: tuple[list[dict], list[dict]] = ([], [])
    """Each folder's aggregate rows (results.json)."""
    split: str = "val"


def compare_runs(
    ours: list[dict], theirs: list[dict], reference: str = "lmls", versus: tuple[str, ...] = (), same: bool = True
) -> list[dict]:
    """Paired differences of success_end between the `reference` runs of `ours` and each other method's runs
    of `theirs` (only `versus`, when given) of the same task, demos and trunk, where both record every
    episode's outcome on the same starts. `same`: both lists are one folder's, so `reference` is not
    compared with itself."""

    def grouped(runs: list[dict]) -> dict[tuple, dict[str, list[dict]]]:
        groups: dict[tuple, dict[str, list[dict]]] = {}
        for run in runs:
            if "outcomes_end" in run:
                key = (run["task"], run["demos"], run["representation"])
                groups.setdefault(key, {}).setdefault(run["method"], []).append(run)
        return groups

    def outcomes(members: list[dict]) -> np.ndarray:
        return np.array([r["outcomes_end"] for r in sorted(members, key=lambda r: r["seed"])])

    def weights(members: list[dict]) -> list[tuple | None]:
        return [_trained_weights(r) for r in sorted(members, key=lambda r: r["seed"])]

    mine, other = grouped(ours), grouped(theirs)
    rows = []
    for key, methods in sorted(mine.items()):
        if reference not in methods or key not in other:
            continue
        a = outcomes(methods[reference])
        mine_weights = weights(methods[reference])
        base_seeds = {r.get("eval_base_seed") for r in methods[reference]}
        for method, members in sorted(other[key].items()):
            if (same and method == reference) or (versus and method not in versus):
                continue
            b = outcomes(members)
            if a.shape[1:] != b.shape[1:] or base_seeds != {r.get("eval_base_seed") for r in members}:
                continue  # not the same starts
            # a folder's runs evaluated again in another (another stop test) are the same trained runs on both
            # sides; random actions name the LMLS run whose candidates they draw, so the method must match too
            same_runs = method == reference and None not in mine_weights and mine_weights == weights(members)
            difference = paired_difference(a, b, same_runs=same_runs)
            task, demos, representation = key
            rows.append(
                {
                    "task": task,
                    "demos": demos,
                    "representation": representation,
                    "method": reference,
                    "versus": method,
                    "difference": difference.estimate,
                    "ci95": difference.as_list(),
                    "verdict": verdict(difference, min(len(a), len(b))),
                    "seeds": [int(a.shape[0]), int(b.shape[0])],
                    "starts": int(a.shape[1]),
                    "same_runs": same_runs,
                }
            )
    return rows


def _trained_weights(run: dict) -> tuple | None:
    """What names the weights a bench run evaluated, for telling whether two folders hold the same trained run:
    its checkpoint's content digest where recorded, else its checkpoint path with the digests of the data and
    trunk it trained from (the path alone names a configuration, the same for a run retrained from other files
    of the same recipe). None where the run records no checkpoint."""
    if run.get("checkpoint_digest"):
        return ("checkpoint", run["checkpoint_digest"])
    if run.get("checkpoint") is None:
        return None
    return ("path", run["checkpoint"], json.dumps(run.get("dataset_digest"), sort_keys=True), run.get("trunk_digest"))


def _folder(path: Path) -> tuple[dict, dict]:
    """A results folder's bench_config.json (with the settings added since, at the value its runs had) and its
    results.json."""
    from lmls.evaluation.bench_folder import ADDED_OPTIONS

    fix = "give a folder written by lmls bench (--out)"
    config = read_json(path / "bench_config.json", ConfigError, fix=fix)
    config = {k: v for k, v in ADDED_OPTIONS.items() if k not in config} | config
    return config, read_json(path / "results.json", ConfigError, fix=fix)


def compare_folders(config: CompareConfig) -> Comparison:
    """Refuses two folders of different protocols, then compares `config.method` of `ours` with `theirs`."""
    ours_config, ours = _folder(config.ours)
    theirs_config, theirs = _folder(config.theirs)
    protocol = [k for k in PROTOCOL_KEYS if ours_config.get(k) != theirs_config.get(k)]
    if protocol:
        was = ", ".join(f"{k}={ours_config.get(k)!r} against {theirs_config.get(k)!r}" for k in protocol)
        raise ConfigError(
            f"{config.ours} and {config.theirs} were evaluated under different protocols ({was}): their runs do "
            "not share starts, goals or success tests, so they cannot be compared paired"
        )
    keys = sorted((set(ours_config) | set(theirs_config)) - set(PROTOCOL_KEYS) - {"suite"})
    recipe = {k: (ours_config.get(k), theirs_config.get(k)) for k in keys if ours_config.get(k) != theirs_config.get(k)}
    same = config.ours.resolve() == config.theirs.resolve()
    rows = compare_runs(ours.get("runs", []), theirs.get("runs", []), config.method, config.versus, same)
    if not rows:
        wanted = f" ({', '.join(config.versus)})" if config.versus else ""
        raise ConfigError(
            f"no runs to compare: {config.ours} has no {config.method} runs on the starts of {config.theirs}'s "
            f"methods{wanted} for the same task, demos and trunk"
        )
    aggregates = (ours.get("aggregates", []), theirs.get("aggregates", []))
    return Comparison((config.ours, config.theirs), recipe, rows, aggregates, str(ours_config.get("split", "val")))


def plot_comparison(comparison: Comparison, path: Path) -> None:
    """Bars per task: the compared method of the first folder (labelled with its side of the settings that
    differ), then each method it was compared with from the second."""
    from lmls.evaluation.bench_report import METHOD_NAMES, task_bars

    method = comparison.rows[0]["method"]
    keys = {(r["task"], r["demos"], r["representation"]) for r in comparison.rows}

    def compared(rows: list[dict], name: str) -> list[dict]:
        return [r for r in rows if r["method"] == name and (r["task"], r["demos"], r["representation"]) in keys]

    def label(name: str, side: int) -> str:
        settings = ", ".join(f"{k}={v[side]}" for k, v in comparison.recipe_differences.items())
        return f"{METHOD_NAMES.get(name, name)} ({settings})" if settings and name == method else METHOD_NAMES[name]

    ours, theirs = comparison.aggregates
    series = [(label(method, 0), method, compared(ours, method))]
    for versus in sorted({r["versus"] for r in comparison.rows}, key=lambda m: (m != method, m)):
        series.append((label(versus, 1), versus, compared(theirs, versus)))
    task_bars(path, series, comparison.split)


def comparison_table(comparison: Comparison) -> list[str]:
    """Markdown: the settings in which the recipes differ, then a row per paired difference."""
    from lmls.evaluation.bench_report import METHOD_NAMES

    ours, theirs = comparison.folders
    lines = []
    if comparison.recipe_differences:
        differing = "; ".join(f"{k}: {a!r} / {b!r}" for k, (a, b) in comparison.recipe_differences.items())
        lines += [f"Recipes differ ({ours} / {theirs}): {differing}.", ""]
    lines += [
        f"success_end of each {ours} run minus the {theirs} runs', on the same starts and goals; the 95% interval "
        "resamples each side's seeds and, for both at once, the starts; a row marked * compares the same trained "
        "runs evaluated two ways, which are resampled together.",
        "",
        "| task | demos | trunk | method | minus | difference (points) | 95% CI | verdict | seeds |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in comparison.rows:
        low, high = row["ci95"]
        name = METHOD_NAMES.get(row["method"], row["method"])
        versus = METHOD_NAMES.get(row["versus"], row["versus"])
        lines.append(
            f"| {row['task']} | {row['demos']} | {row['representation']} | {name} | {versus} | "
            f"{100 * row['difference']:+.0f} | {100 * low:+.0f} to {100 * high:+.0f} | {row['verdict']} | "
            f"{row['seeds'][0]} / {row['seeds'][1]}{' *' if row.get('same_runs') else ''} |"
        )
    return lines


def write_comparison(comparison: Comparison, config: CompareConfig, path: Path) -> None:
    """The comparison as JSON at `path`, with the command that makes it and the lmls version."""
    import shlex

    from lmls import __version__

    ours, theirs = comparison.folders
    command = ["lmls", "compare", str(ours), str(theirs), "--method", config.method]
    command += ["--versus", *config.versus] if config.versus else []
    record = {
        "command": shlex.join(command),
        "lmls_version": __version__,
        "ours": str(ours),
        "theirs": str(theirs),
        "recipe_differences": {k: list(v) for k, v in comparison.recipe_differences.items()},
        "comparisons": comparison.rows,
    }
    write_text(path, json.dumps(record, indent=2) + "\n")
