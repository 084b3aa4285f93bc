"""lmls compare: paired differences across two bench results folders of one protocol."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lmls.cli import main
from lmls.errors import ConfigError
from lmls.evaluation.bench_compare import CompareConfig, compare_folders, compare_runs
from lmls.evaluation.statistics import paired_difference

STARTS = 20


def _run(method: str, seed: int, outcomes: list[int], task: str = "push", base_seed: int = 2000) -> dict:
    lmls_run = f"runs/{task}-lmls-s{seed}/checkpoints/best"  # random actions draw from the LMLS run's candidates
    return {
        "checkpoint": lmls_run if method in ("lmls", "random") else f"runs/{task}-{method}-s{seed}/checkpoints/best",
        "method": method,
        "task": task,
        "demos": 100,
        "representation": "pretrain",
        "seed": seed,
        "outcomes_end": outcomes,
        "eval_base_seed": base_seed,
    }


def _outcomes(rng: np.random.Generator, rate: float) -> list[int]:
    return [int(x) for x in rng.random(STARTS) < rate]


def _aggregate(runs: list[dict]) -> list[dict]:
    """What the bench aggregates of each method's runs, as far as the plot reads it."""
    rows = []
    for method in sorted({r["method"] for r in runs}):
        counts = [sum(r["outcomes_end"]) for r in runs if r["method"] == method]
        rate = sum(counts) / (STARTS * len(counts))
        rows.append({"method": method, "task": "push", "demos": 100, "representation": "pretrain"})
        rows[-1] |= {"rule": "success_end", "per_seed": counts, "episodes": STARTS * len(counts)}
        rows[-1] |= {"rate": rate, "ci95": [max(0.0, rate - 0.1), min(1.0, rate + 0.1)]}
    return rows


def _folder(path: Path, runs: list[dict], **config: object) -> Path:
    path.mkdir(parents=True)
    settings = {"protocol_version": 3, "suite": "table1", "split": "test", "goal": "independent"}
    settings |= {"episodes": STARTS, "max_steps": 150, "stop_rule": "none"} | config
    (path / "bench_config.json").write_text(json.dumps(settings))
    (path / "results.json").write_text(json.dumps({"runs": runs, "aggregates": _aggregate(runs)}))
    return path


def test_two_folders_are_compared_paired_on_their_starts(tmp_path: Path, capsys) -> None:
    rng = np.random.default_rng(0)
    stopped = [_run("lmls", s, _outcomes(rng, 0.8)) for s in range(3)]
    plain = [_run("lmls", s, _outcomes(rng, 0.3)) for s in range(3)] + [_run("bc", s, [0] * STARTS) for s in range(3)]
    plain += [_run("random", s, [0] * STARTS) for s in range(3)]
    plain.append(_run("ibc", 0, [1] * STARTS, base_seed=1000))  # other starts: never paired
    ours = _folder(tmp_path / "stop", stopped, stop_rule="val")
    theirs = _folder(tmp_path / "plain", plain)

    comparison = compare_folders(CompareConfig(ours, theirs))
    assert comparison.recipe_differences == {"stop_rule": ("val", "none")}
    rows = {row["versus"]: row for row in comparison.rows}
    assert sorted(rows) == ["bc", "lmls", "random"]  # LMLS against itself across folders; IBC's starts differ
    mine = np.array([r["outcomes_end"] for r in stopped])
    expected = paired_difference(mine, np.zeros((3, STARTS)))
    assert rows["bc"]["difference"] == pytest.approx(expected.estimate)
    assert rows["bc"]["ci95"] == pytest.approx(expected.as_list())
    assert rows["bc"]["verdict"] == "better" and rows["bc"]["seeds"] == [3, 3]
    # the same trained runs evaluated two ways are resampled together; random actions name the LMLS runs'
    # checkpoints but are other runs
    itself = paired_difference(mine, np.array([r["outcomes_end"] for r in plain[:3]]), same_runs=True)
    assert rows["lmls"]["same_runs"] and rows["lmls"]["ci95"] == pytest.approx(itself.as_list())
    assert not rows["random"]["same_runs"] and not rows["bc"]["same_runs"]
    assert [row["versus"] for row in compare_folders(CompareConfig(ours, theirs, versus=("bc",))).rows] == ["bc"]

    # within one folder a method is not compared with itself (the bench's own comparisons)
    assert [row["versus"] for row in compare_runs(plain, plain)] == ["bc", "random"]

    out, plot = tmp_path / "cmp.json", tmp_path / "cmp.png"
    main(["compare", str(ours), str(theirs), "--out", str(out), "--plot", str(plot)])
    assert plot.stat().st_size > 0
    printed = capsys.readouterr().out
    assert "Recipes differ" in printed and "stop_rule: 'val' / 'none'" in printed
    assert "| push | 100 | pretrain | LMLS | BC |" in printed
    record = json.loads(out.read_text())
    assert record["command"] == f"lmls compare {ours} {theirs} --method lmls" and len(record["comparisons"]) == 3


def test_runs_are_the_same_trained_runs_only_where_their_weights_are(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    mine = [_run("lmls", s, _outcomes(rng, 0.6)) | {"trunk_digest": "aaaa"} for s in range(3)]
    again = [dict(r, outcomes_end=_outcomes(rng, 0.3)) for r in mine]  # the same runs under another stop test

    def same_runs(theirs: list[dict]) -> bool:
        return compare_runs(mine, theirs, same=False)[0]["same_runs"]

    assert same_runs(again)
    # retrained from another trunk of the same recipe: the bench's checkpoint path is the same, the weights not
    assert not same_runs([r | {"trunk_digest": "bbbb"} for r in again])
    assert not same_runs([r | {"dataset_digest": {"data": "cccc"}} for r in again])
    # a recorded checkpoint digest decides: equal digests at other paths are the same weights, others not
    digested = [r | {"checkpoint_digest": f"d{r['seed']}"} for r in mine]
    moved = [
        r | {"checkpoint": f"elsewhere/s{r['seed']}", "outcomes_end": o["outcomes_end"]}
        for r, o in zip(digested, again, strict=True)
    ]
    assert compare_runs(digested, moved, same=False)[0]["same_runs"]
    assert not compare_runs(digested, [r | {"checkpoint_digest": "other"} for r in moved], same=False)[0]["same_runs"]


def test_folders_of_other_protocols_or_without_the_method_are_refused(tmp_path: Path) -> None:
    runs = [_run("lmls", 0, [1] * STARTS), _run("bc", 0, [0] * STARTS)]
    test = _folder(tmp_path / "test", runs)
    val = _folder(tmp_path / "val", runs, split="val", goal="replica")
    with pytest.raises(ConfigError, match=r"different protocols \(split='test' against 'val', goal="):
        compare_folders(CompareConfig(test, val))
    with pytest.raises(ConfigError, match="no iql runs"):
        compare_folders(CompareConfig(test, test, method="iql"))
    with pytest.raises(ConfigError, match="bench_config.json"):
        compare_folders(CompareConfig(tmp_path / "missing", test))
