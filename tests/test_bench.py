"""`lmls bench`: the smoke suite end to end, resume, refusal to mix, and the paper-layout tables."""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lmls.config_io import config_to_dict
from lmls.errors import ConfigError, UnknownNameError
from lmls.evaluation import bench, cell_stages, rollout
from lmls.evaluation.bench import (
    BenchConfig,
    _identity,
    _sides,
    plan_bench,
    resolve,
    run_bench,
    run_key,
    select_cells,
    task_revisions,
)
from lmls.evaluation.bench_folder import PROTOCOL_VERSION, check_folder, evaluation_protocol, migrate_folder
from lmls.evaluation.bench_report import differing_inputs, paper_rate, write_report
from lmls.evaluation.cell_stages import digest, sim_task
from lmls.evaluation.suites import SUITES, Cell
from lmls.file_lock import locked
from lmls.models.checkpoint import checkpoint_digest
from lmls.models.config import TrunkWeights


def _check_folder(out: Path, bench_: bench.Bench, write: bool = True) -> None:
    check_folder(out, _identity(bench_), write)


def test_smoke_suite_runs_every_method_on_the_same_starts_then_resumes(tmp_path: Path) -> None:
    config = BenchConfig("smoke", out=tmp_path / "results", work=tmp_path / "work", progress=False)
    out = run_bench(config)
    record = json.loads((out / "results.json").read_text())
    runs = record["runs"]
    assert {(r["method"], r["task"], r["representation"]) for r in runs} == {
        ("lmls", "push", "pretrain"),
        ("bc", "push", "pretrain"),
        ("ibc", "push", "pretrain"),
        ("iql", "push", "pretrain"),
        ("lmls-nodyn", "push", "pretrain"),
        ("distance-only", "push", "pretrain"),
        ("lmls", "push", "random"),
        ("lmls", "obstacle-push", "pretrain"),
        ("bc", "obstacle-push", "pretrain"),
    }
    for run in runs:
        assert run["episodes"] == 2 and run["eval_base_seed"] == 2000 and run["eval_split"] == "test"
        assert 0 <= run["success_end"] <= 2 and 0 <= run["success_any"] <= 2 and len(run["outcomes_end"]) == 2
        assert run["eval_goal"] == "independent" and run["goal_camera_offset_cm"] >= 0
        info = json.loads((Path(run["eval_dir"]) / "eval_info.json").read_text())
        assert info["checkpoint_digest"] == checkpoint_digest(Path(run["checkpoint"]))  # the weights it ran
        assert [r["seed"] for r in info["records"]] == [r["seed"] for r in first_records(runs)]  # identical starts
        assert info["controller"] == {"lmls-nodyn": "lmls", "distance-only": "neighbours"}.get(
            run["method"], run["method"]
        )
    pushes = {r["method"]: r for r in runs if r["task"] == "push" and r["representation"] == "pretrain"}
    assert pushes["distance-only"]["checkpoint"] == pushes["lmls-nodyn"]["checkpoint"]  # one run, planned without F
    # every run trained from scratch but that one, which found lmls-nodyn's run finished (nothing left to train)
    assert [r["method"] for r in runs if r["resumed_from_epoch"]] == ["distance-only"]
    assert all("sides" in r for r in runs if r["task"] == "obstacle-push")
    # every run names its dataset's contents: one per task here, as each task has one dataset
    digests = {(r["task"], r["dataset_digest"]["data"], r["dataset_digest"]["videos"]) for r in runs}
    assert len(digests) == len({r["task"] for r in runs}) == 2
    assert record["wall_seconds"] > 0 and record["peak_rss_mb"] > 100
    # the pre-trained trunks never saw the cell's task: push's and obstacle-push's share one without push
    trunks = sorted(p.name for p in (tmp_path / "work" / "trunks").iterdir() if not p.name.startswith("."))
    assert trunks == ["pick-place+door-open+dial-turn-1demos-2steps-32px-tilt15"]
    # every run on it names the trunk file's contents; the random-init trunk has no file to name
    trunk = tmp_path / "work" / "trunks" / trunks[0] / "trunk.safetensors"
    expected = hashlib.sha1(trunk.read_bytes()).hexdigest()[:16]
    assert {r.get("trunk_digest") for r in runs if r["representation"] == "pretrain"} == {expected}
    assert [r.get("trunk_digest") for r in runs if r["representation"] == "random"] == [None]
    # the paper's push runs on push-correct, every dataset with the camera pitched 15 degrees (and evaluation too)
    data = sorted(p.name for p in (tmp_path / "work" / "data").iterdir() if not p.name.startswith("."))
    assert "push-correct-4-32px-tilt15" in data and not any(n.startswith("push-4") for n in data)
    for run in runs:
        info = json.loads((Path(run["eval_dir"]) / "eval_info.json").read_text())
        assert info["task"] == {"push": "push-correct"}.get(run["task"], run["task"])
    tables = (out / "tables.md").read_text()
    assert "| LMLS, no dynamics loss | push | 4 | pretrain | 1 | " in tables and (out / "per_task.png").is_file()
    checkpoints = {run["checkpoint"]: Path(run["checkpoint"]).stat().st_mtime_ns for run in runs}
    run_bench(replace(config, progress=True))  # finished cells are reused, not retrained (progress is not identity)
    assert {c: Path(c).stat().st_mtime_ns for c in checkpoints} == checkpoints
    # a filtered --redo recomputes only its cells and keeps the folder's other runs
    run_bench(replace(config, methods=("bc",), tasks=("obstacle-push",), redo=True))
    again = json.loads((out / "results.json").read_text())
    assert sorted(map(run_key, again["runs"])) == sorted(map(run_key, runs)) and again["suite_cells"] == 9
    assert (
        again["wall_seconds"] > record["wall_seconds"] and "9 of the suite's 9 runs" in (out / "tables.md").read_text()
    )
    # a fresh clone has the results folder but not the work cache: recorded cells are kept, nothing is recomputed
    shutil.rmtree(tmp_path / "work")
    run_bench(config)
    assert not (tmp_path / "work").exists() and json.loads((out / "results.json").read_text()) == again
    with pytest.raises(ConfigError, match=r"made with episodes=2 \(now 3\)"):
        run_bench(BenchConfig("smoke", out=tmp_path / "results", work=tmp_path / "work", episodes=3, progress=False))


def test_a_folder_of_protocol_version_1_is_refused_until_migrated_then_checked_as_it_was_made(tmp_path: Path) -> None:
    """Version-1 folders lack protocol_version and the settings all their runs shared (push_task, tilt, the
    evaluation protocol); --migrate fills those in once, and the folder is then checked as any other."""
    out = tmp_path / "results"
    out.mkdir()
    config = resolve(BenchConfig("smoke", out=out, work=tmp_path / "work", tasks=("push",), methods=("bc",)))
    old = {k: v for k, v in _identity(config).items() if not k.startswith("evaluation.")}
    del old["push_task"], old["tilt"]  # what bench_config.json held before the two fields existed
    (out / "bench_config.json").write_text(json.dumps(old))
    refused = rf"protocol version 1, and this lmls writes version {PROTOCOL_VERSION}; .* --migrate"
    with pytest.raises(ConfigError, match=refused):
        _check_folder(out, config)
    assert migrate_folder(out).endswith(f"migrated from protocol version 1 to {PROTOCOL_VERSION}")
    migrated = json.loads((out / "bench_config.json").read_text())
    assert migrated["protocol_version"] == PROTOCOL_VERSION and migrated["split"] == "val"
    assert migrated["goal"] == "replica" and "evaluation.seed" not in migrated  # seed 1000 is the val split
    assert migrate_folder(out).endswith("nothing to migrate")
    with pytest.raises(
        ConfigError,
        match=r"goal='replica' \(now 'independent'\), push_task='push' \(now 'push-correct'\), "
        r"split='val' \(now 'test'\), tilt=0.0 \(now 15.0\)",
    ):
        _check_folder(out, config)
    old_values = replace(config.config, push_task="push", tilt=0.0, split="val", goal="replica")
    _check_folder(out, resolve(old_values))  # accepted: the values its runs were made with
    assert json.loads((out / "bench_config.json").read_text())["push_task"] == "push"


def test_a_folder_made_before_a_revision_of_the_experts_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "results"
    out.mkdir()
    config = resolve(BenchConfig("multimodal", out=out, work=tmp_path / "work"))
    assert task_revisions(config) == {"obstacle-push": 1}
    assert task_revisions(resolve(BenchConfig("table1"))) == {}  # the paper's tasks: folders resume as before
    old = {k: v for k, v in _identity(config).items() if k != "task_revisions"}
    (out / "bench_config.json").write_text(json.dumps(old))  # saved before task_revisions existed: revision 0
    migrate_folder(out)
    with pytest.raises(ConfigError, match=r"task_revisions=\{\} \(now \{'obstacle-push': 1\}\)"):
        _check_folder(out, config)


def test_other_evaluation_defaults_are_refused_by_the_folder_and_get_their_own_evaluations(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "results"
    config = resolve(BenchConfig("smoke", out=out, work=tmp_path / "work"))
    _check_folder(out, config)
    saved = json.loads((out / "bench_config.json").read_text())
    assert saved["split"] == "test" and saved["goal"] == "independent"
    assert saved["evaluation.planner.gripper_threshold"] == 0.5 and "evaluation.split" not in saved

    evaluated = _fake_rollouts(monkeypatch)
    cell, checkpoint = Cell("lmls", "push", 1, "pretrain", 0), _fake_checkpoint(tmp_path)
    cell_stages.evaluate(config, cell, checkpoint)
    cell_stages.evaluate(config, cell, checkpoint)  # cached
    budget = config.budget
    key = {"episodes": budget.episodes, "max_steps": budget.max_steps, "checkpoint": str(checkpoint)}
    key |= {"split": "test", "goal": "independent", "goal_offset": [1.0, 2.0]}
    assert len(evaluated) == 1 and evaluated[0].out.name.endswith(digest(key | {"protocol": evaluation_protocol()}))

    changed = evaluation_protocol() | {"planner.gripper_threshold": 0.7}  # as if lmls eval's default changed
    monkeypatch.setattr(bench, "evaluation_protocol", lambda: changed)
    monkeypatch.setattr(cell_stages, "evaluation_protocol", lambda: changed)
    with pytest.raises(ConfigError, match=r"evaluation.planner.gripper_threshold=0.5 \(now 0.7\); evaluation.\* are"):
        _check_folder(out, config)
    cell_stages.evaluate(config, cell, checkpoint)
    assert len(evaluated) == 2 and evaluated[1].out != evaluated[0].out  # not the other protocol's evaluation


def _fake_checkpoint(tmp_path: Path, method: str = "lmls") -> Path:
    """A checkpoint folder holding what the evaluation stage reads of it: the method that trained it."""
    checkpoint = tmp_path / "checkpoint"
    checkpoint.mkdir()
    (checkpoint / "config.json").write_text(json.dumps({"method": method, "model": {}}))
    (checkpoint / "model.safetensors").write_bytes(b"")
    return checkpoint


def _write_evaluation(eval_config: rollout.EvalConfig, records: list[dict] | None = None, **summary: object) -> None:
    """The eval_info.json an evaluation under `eval_config` writes, with `records` and `summary` in it."""
    eval_config.out.mkdir(parents=True)
    info = {"config": config_to_dict(eval_config), "split": eval_config.split.value, **summary}
    if records is not None:
        info["records"] = records
    (eval_config.out / "eval_info.json").write_text(json.dumps(info))


def _fake_rollouts(monkeypatch: pytest.MonkeyPatch, records: list[dict] | None = None, **summary: object) -> list:
    """Replaces the simulator's evaluation: each writes `records` and `summary`; returns the configs it ran."""
    evaluated: list[rollout.EvalConfig] = []

    def fake_evaluate(eval_config: rollout.EvalConfig) -> None:
        evaluated.append(eval_config)
        _write_evaluation(eval_config, records, **summary)

    monkeypatch.setattr(rollout, "evaluate", fake_evaluate)
    return evaluated


def test_stop_rule_val_chooses_lambda_on_a_val_evaluation_and_reports_with_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "results"
    config = resolve(BenchConfig("smoke", out=out, work=tmp_path / "work", stop_rule="val"))
    # the first start is solved at step 2 and undone by the end: a lambda between -0.9 and -0.3 stops it solved;
    # the second is solved at the end only, which such a lambda keeps and which alone asks for no stop at all
    records = [{"distance_trace": [-0.1, -0.9, -0.3], "solved_trace": [False, True, False], "success_end": False}]
    records += [{"distance_trace": [-0.1, -0.5, -0.95], "solved_trace": [False, False, True], "success_end": True}]
    records = [r | {"steps": 3, "success_any": True, "seed": k} for k, r in enumerate(records)]
    evaluated = _fake_rollouts(monkeypatch, records)
    checkpoint = _fake_checkpoint(tmp_path)
    info = cell_stages.evaluate(config, Cell("lmls", "push", 1, "pretrain", 0), checkpoint)
    val, test = evaluated
    assert val.split.value == "val" and val.planner.stop_distance is None and test.split.value == "test"
    chosen = info["stop_rule"]["stop_distance"]  # a threshold alone does it: the first family tried
    assert -0.9 < chosen <= -0.3 and test.planner.stop_distance == chosen and test.planner.stop_patience is None
    assert (
        info["stop_rule"]["val_success_end_without_stop"] == 1 and info["stop_rule"]["val_success_end_with_stop"] == 2
    )
    # held out, each start is scored under the test chosen on the other: the first under no stop (fails), the
    # second under the first's lambda (holds), so 1 where in-sample says 2
    held_out = info["stop_rule"]["val_held_out_tests"]
    assert info["stop_rule"]["val_success_end_held_out"] == 1 and held_out[0]["stop_distance"] is None
    assert -0.9 < held_out[1]["stop_distance"] <= -0.3
    assert info["stop_rule"]["val_eval_dir"] == str(val.out) and info["eval_dir"] == str(test.out)
    cell_stages.evaluate(config, Cell("lmls", "push", 1, "pretrain", 0), checkpoint)
    assert len(evaluated) == 2  # both cached
    # a cached val evaluation made before records held their traces is run again
    shutil.rmtree(val.out)
    _write_evaluation(val, [{k: v for k, v in r.items() if "trace" not in k} for r in records])
    cell_stages.evaluate(config, Cell("lmls", "push", 1, "pretrain", 0), checkpoint)
    assert len(evaluated) == 3 and evaluated[2].out == val.out
    # BC has no distance: one evaluation, no stop rule
    (checkpoint / "config.json").write_text(json.dumps({"method": "bc", "model": {}}))
    assert "stop_rule" not in cell_stages.evaluate(config, Cell("bc", "push", 1, "pretrain", 0), checkpoint)
    assert len(evaluated) == 4 and evaluated[3].split.value == "test"


def test_stop_rule_val_on_the_val_split_reports_each_start_held_out(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With --split val, the starts the stop test is chosen on are the reported ones: one val evaluation without
    a stop, each start scored under the test chosen on the other half, never an in-sample second rollout."""
    config = resolve(BenchConfig("smoke", out=tmp_path / "results", work=tmp_path / "work", stop_rule="val"))
    config = resolve(replace(config.config, split="val", goal="replica"))
    # starts 0, 1 and 2 are solved at step 1 and undone by the end, start 3 is solved at its last step only:
    # fold 0's test (chosen on starts 1 and 3) is a lambda in (-0.9, -0.5], which stops each in time; fold 1's
    # (chosen on starts 0 and 2) stops start 1 at step 1 and leaves start 3 to its solved last step
    undone = {"distance_trace": [-0.1, -0.9, -0.3], "solved_trace": [False, True, False], "success_end": False}
    late = {"distance_trace": [-0.1, -0.5, -0.95], "solved_trace": [False, False, True], "success_end": True}
    records = [r | {"steps": 3, "success_any": True, "seed": k} for k, r in enumerate([undone, undone, undone, late])]
    summary = {"successes": 1, "successes_any": 4, "success_rate": 0.25, "ci95": [0.0, 1.0]}
    evaluated = _fake_rollouts(monkeypatch, records, **summary)
    checkpoint = _fake_checkpoint(tmp_path)
    info = cell_stages.evaluate(config, Cell("lmls", "push", 1, "pretrain", 0), checkpoint)
    (val,) = evaluated  # no second rollout under the chosen test
    assert val.split.value == "val" and val.planner.stop_distance is None and info["eval_dir"] == str(val.out)
    assert info["stop_rule"]["reported"] == "held out" and info["stop_rule"]["val_success_end_held_out"] == 4
    assert [r["success_end"] for r in info["records"]] == [True, True, True, True] and info["successes"] == 4
    assert [r["stopped_at"] for r in info["records"]] == [1, 1, 1, 2] and info["records"][0]["steps"] == 2
    assert info["successes_any"] == 4 and info["ci95"][1] == 1.0 and "other folds" in info["stop_scoring"]
    # an episode its fold's test stops before it was ever solved counts as failed at the end and at any step
    records[0] = records[0] | {"distance_trace": [-0.95, -0.9, -0.3], "solved_trace": [False, True, False]}
    shutil.rmtree(val.out)
    info = cell_stages.evaluate(config, Cell("lmls", "push", 1, "pretrain", 0), checkpoint)
    assert info["records"][0]["stopped_at"] == 0 and info["records"][0]["steps"] == 1
    assert info["records"][0]["success_end"] is False and info["records"][0]["success_any"] is False
    assert info["successes"] == info["stop_rule"]["val_success_end_held_out"]  # the record is the cross-fit's count


def test_a_version_3_folder_drops_its_in_sample_val_stop_runs_when_migrated(tmp_path: Path) -> None:
    """Version 3 reported --split val --stop-rule val runs in-sample; migrating drops exactly those runs (the
    next invocation scores them again), keeps the rest and says how many it dropped."""
    out = tmp_path / "results"
    config = resolve(BenchConfig("smoke", out=out, work=tmp_path / "work", tasks=("push",), methods=("bc",)))
    out.mkdir()
    (out / "bench_config.json").write_text(json.dumps(_identity(config) | {"protocol_version": 3}))
    run = {"method": "lmls", "task": "push", "demos": 4, "representation": "pretrain", "episodes": 2}
    runs = [run | {"seed": 0, "eval_split": "val", "stop_rule": {"rule": "val"}}]
    runs += [run | {"seed": 1, "eval_split": "val"}, run | {"seed": 0, "eval_split": "test", "stop_rule": {}}]
    (out / "results.json").write_text(json.dumps({"runs": runs}))
    said = migrate_folder(out, lambda kept: {"aggregates": len(kept)})
    dropped = "1 runs it cannot convert were dropped, and the same command makes them again"
    assert said.endswith(f"to {PROTOCOL_VERSION}; {dropped}")
    migrated = json.loads((out / "results.json").read_text())
    assert migrated["runs"] == runs[1:] and migrated["aggregates"] == 2
    assert json.loads((out / "bench_config.json").read_text())["protocol_version"] == PROTOCOL_VERSION


def test_gripper_patience_reaches_every_evaluation_and_keys_it_apart(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    evaluated = _fake_rollouts(monkeypatch)
    checkpoint = _fake_checkpoint(tmp_path, "bc")
    cell = Cell("bc", "push", 1, "pretrain", 0)
    for patience in (1, 2, 1):
        work = BenchConfig("smoke", out=tmp_path / f"results-{patience}", work=tmp_path / "work")
        cell_stages.evaluate(resolve(replace(work, gripper_patience=patience)), cell, checkpoint)
    assert [e.planner.gripper_patience for e in evaluated] == [1, 2]  # the third is the first's, cached
    budget = resolve(BenchConfig("smoke", work=tmp_path / "work")).budget
    key = {"episodes": budget.episodes, "max_steps": budget.max_steps, "checkpoint": str(checkpoint)}
    key |= {"split": "test", "goal": "independent", "goal_offset": [1.0, 2.0], "protocol": evaluation_protocol()}
    assert evaluated[0].out.name.endswith(digest(key))  # at 1, the key evaluations always had
    assert evaluated[1].out.name.endswith(digest(key | {"gripper_patience": 2}))
    with pytest.raises(ConfigError, match="gripper_patience"):
        BenchConfig("smoke", gripper_patience=0)
    # a folder made before the option holds runs whose gripper followed G at once
    out = tmp_path / "results"
    config = resolve(BenchConfig("smoke", out=out, work=tmp_path / "work"))
    old = {"protocol_version": PROTOCOL_VERSION} | {
        k: v for k, v in _identity(config).items() if k != "gripper_patience"
    }
    out.mkdir()
    (out / "bench_config.json").write_text(json.dumps(old))
    _check_folder(out, config)
    with pytest.raises(ConfigError, match=r"gripper_patience=1 \(now 2\)"):
        _check_folder(out, resolve(BenchConfig("smoke", out=out, work=tmp_path / "work", gripper_patience=2)))


def test_settings_added_later_at_their_old_behaviour_leave_the_protocol_as_it_was() -> None:
    """The stop tests came after evaluations and folders were made: at their defaults (no patience, no rise) they
    are not part of the protocol, so those evaluations stay cached and those folders are not refused."""
    protocol = evaluation_protocol()
    assert "planner.stop_distance" in protocol and protocol["planner.stop_distance"] is None
    assert "planner.stop_patience" not in protocol and "planner.stop_rise" not in protocol


def test_the_encoder_paths_keep_the_protocol_key_that_traced_and_eager_had() -> None:
    """planner.encoder replaced the boolean planner.optimize_encoder: traced and eager are written as that key was
    (so folders and cached evaluations stay valid), a new path under its own name (so it is never mixed)."""
    from lmls.evaluation.bench_folder import _legacy_encoder

    protocol = evaluation_protocol()
    assert protocol["planner.optimize_encoder"] is True and "planner.encoder" not in protocol
    assert _legacy_encoder({"planner.encoder": "eager"}) == {"planner.optimize_encoder": False}
    assert _legacy_encoder({"planner.encoder": "bf16"}) == {"planner.encoder": "bf16"}


def test_a_folder_made_before_stop_rule_existed_holds_runs_without_a_stop(tmp_path: Path) -> None:
    out = tmp_path / "results"
    out.mkdir()
    config = resolve(BenchConfig("smoke", out=out, work=tmp_path / "work"))
    old = {"protocol_version": PROTOCOL_VERSION} | {k: v for k, v in _identity(config).items() if k != "stop_rule"}
    (out / "bench_config.json").write_text(json.dumps(old))
    with pytest.raises(ConfigError, match=r"stop_rule='none' \(now 'val'\)"):
        _check_folder(out, resolve(BenchConfig("smoke", out=out, work=tmp_path / "work", stop_rule="val")))
    _check_folder(out, config)  # the runs it holds ran to the step limit: accepted
    assert json.loads((out / "bench_config.json").read_text())["stop_rule"] == "none"


def _folder_before(out: Path, config, option: str) -> Path:
    """A results folder made before `option` existed: its bench_config.json leaves the option out."""
    out.mkdir()
    old = {"protocol_version": PROTOCOL_VERSION} | {k: v for k, v in _identity(config).items() if k != option}
    (out / "bench_config.json").write_text(json.dumps(old))
    return out


def test_an_approach_offset_corrects_the_cells_own_demonstrations_not_the_trunks(tmp_path: Path, monkeypatch) -> None:
    collected = []
    monkeypatch.setattr("lmls.evaluation.stages.collect_stage", lambda c: collected.append(c) or c.out)
    monkeypatch.setattr("lmls.evaluation.stages.pretrain_stage", lambda c: None)
    config = resolve(BenchConfig("table1", out=tmp_path / "results", work=tmp_path / "work", approach_offset=1.5))
    own = cell_stages.dataset(config, "pick-place", 100)
    cell_stages.trunk(config, Cell("lmls", "pick-place", 100, "pretrain", 0))
    assert own.name == "pick-place-100-128px-tilt15-offset1.5cm" and collected[0].approach_offset == 1.5
    assert {c.approach_offset for c in collected[1:]} == {0.0} and len(collected) == 1 + 3  # the other tasks
    assert all("offset" not in c.out.name for c in collected[1:])
    plain = resolve(BenchConfig("table1", out=tmp_path / "results", work=tmp_path / "work"))
    assert cell_stages.dataset(plain, "pick-place", 100).name == "pick-place-100-128px-tilt15"
    out = _folder_before(tmp_path / "old", plain, "approach_offset")
    _check_folder(out, plain)  # a folder that predates the option holds the experts' own demonstrations
    with pytest.raises(ConfigError, match=r"approach_offset=0.0 \(now 1.5\)"):
        _check_folder(out, config)
    with pytest.raises(ConfigError, match=r"approach_offset must be in \[0, 10\] cm"):
        BenchConfig("table1", approach_offset=-1.0)


def test_mixed_demonstrators_make_the_cells_own_data_and_a_folder_keeps_one_regime(tmp_path: Path, monkeypatch) -> None:
    collected = []
    monkeypatch.setattr("lmls.evaluation.stages.collect_stage", lambda c: collected.append(c) or c.out)
    monkeypatch.setattr("lmls.evaluation.stages.pretrain_stage", lambda c: None)
    config = resolve(BenchConfig("table1", out=tmp_path / "results", work=tmp_path / "work", demonstrators="mixed"))
    own = cell_stages.dataset(config, "door-open", 100)
    cell_stages.trunk(config, Cell("lmls", "door-open", 100, "pretrain", 0))
    assert own.name == "door-open-100-128px-tilt15-mixed" and collected[0].demonstrators == "mixed"
    assert {c.demonstrators for c in collected[1:]} == {"expert"} and len(collected) == 1 + 3
    assert all("mixed" not in c.out.name for c in collected[1:])
    plain = resolve(BenchConfig("table1", out=tmp_path / "results", work=tmp_path / "work"))
    out = _folder_before(tmp_path / "old", plain, "demonstrators")
    _check_folder(out, plain)  # a folder that predates the option holds the experts' own demonstrations
    with pytest.raises(ConfigError, match=r"demonstrators='expert' \(now 'mixed'\)"):
        _check_folder(out, config)
    with pytest.raises(ConfigError, match="draws each episode's approach offset"):
        BenchConfig("table1", demonstrators="mixed", approach_offset=1.0)


def test_sides_count_the_way_round_and_whether_it_was_the_goal_experts() -> None:
    records = [
        {"object_x_range": [-0.15, 0.01], "expert": "left"},  # left, as the goal's expert went
        {"object_x_range": [-0.02, 0.16], "expert": "left"},  # right, against the goal's expert
        {"object_x_range": [-0.05, 0.05], "expert": "right"},  # into neither lane
        {"object_x_range": [0.0, 0.12], "expert": "right"},  # right, as the goal's expert went
    ]
    assert _sides(records) == {"left": 1, "right": 2, "neither": 1, "goal_side": 2}


def test_the_folder_check_waits_for_another_invocation_holding_the_folder(tmp_path: Path) -> None:
    import threading

    out = tmp_path / "results"
    out.mkdir()
    config = resolve(BenchConfig("smoke", out=out, work=tmp_path / "work"))
    checker = threading.Thread(target=_check_folder, args=(out, config))
    with locked(out / ".lock"):  # as another invocation writing bench_config.json would
        checker.start()
        checker.join(timeout=0.5)
        assert checker.is_alive() and not (out / "bench_config.json").exists()
    checker.join(timeout=10)
    assert not checker.is_alive() and json.loads((out / "bench_config.json").read_text())["suite"] == "smoke"


def test_push_task_must_be_a_push_and_maps_only_the_papers_push() -> None:
    with pytest.raises(
        ConfigError, match=r"push-v3 task \(push, push-carry, push-correct, metaworld:push-v3\), got 'door-open'"
    ):
        BenchConfig("table1", push_task="door-open")
    config = BenchConfig("table1", push_task="push-carry")
    assert [sim_task(config, t) for t in ("push", "pick-place", "obstacle-push")] == [
        "push-carry",
        "pick-place",
        "obstacle-push",
    ]


def test_cell_filters_choose_cells_and_refuse_names_the_suite_lacks() -> None:
    cells = select_cells(resolve(BenchConfig("table1", tasks=("push",), methods=("lmls", "iql"), seeds=2)))
    assert [(c.method, c.task, c.seed) for c in cells] == [
        ("lmls", "push", 0),
        ("lmls", "push", 1),
        ("iql", "push", 0),
        ("iql", "push", 1),
    ]
    assert {c.demos for c in select_cells(resolve(BenchConfig("scaling", demos=(50, 200))))} == {50, 200}
    only_random = select_cells(resolve(BenchConfig("ablation", tasks=("push",), representations=("random",))))
    assert [(c.method, c.representation) for c in only_random] == [("lmls", "random")] * 3
    with pytest.raises(ConfigError, match="--methods lmls-nodyn: not in suite table1; its methods are lmls, bc"):
        select_cells(resolve(BenchConfig("table1", methods=("lmls-nodyn",))))
    with pytest.raises(ConfigError, match="--demos 300: not in suite scaling; its demos are 50, 100, 200, 400, 600"):
        select_cells(resolve(BenchConfig("scaling", demos=(300,))))
    seed_two = select_cells(resolve(BenchConfig("scaling", tasks=("push",), demos=(400,), train_seeds=(2,))))
    assert [(c.method, c.seed) for c in seed_two] == [("lmls", 2), ("bc", 2), ("ibc", 2)]
    refused = "--train-seeds 3: not in suite scaling with --seeds 3; its train seeds are 0, 1, 2"
    with pytest.raises(ConfigError, match=refused):
        select_cells(resolve(BenchConfig("scaling", train_seeds=(3,))))


def fake_evaluation(successes: int, episodes: int, eval_dir: Path) -> dict:
    """What cell_stages.evaluate returns, for an evaluation whose first `successes` episodes ended solved (and
    one more solved at some step)."""
    records = [
        {"success_end": k < successes, "success_any": k <= successes, "seed": k, "episode": k} for k in range(episodes)
    ]
    return {
        "episodes": episodes,
        "successes": successes,
        "success_rate": successes / episodes,
        "ci95": [0.1, 0.9],
        "successes_any": sum(r["success_any"] for r in records),
        "split": "test",
        "goal": "independent",
        "goal_camera_offset_cm": 1.0,
        "goal_camera_offset_deg": 0.0,
        "goal_fallbacks": 0,
        "seeds": {"base_seed": 2000},
        "eval_dir": str(eval_dir),
        "seconds": 1.0,
        "records": records,
    }


def first_records(runs: list[dict]) -> list[dict]:
    return json.loads((Path(runs[0]["eval_dir"]) / "eval_info.json").read_text())["records"]


def test_unknown_suite_lists_the_valid_ones() -> None:
    with pytest.raises(UnknownNameError, match="table1, scaling, ablation, multimodal, smoke"):
        BenchConfig("table2")
    with pytest.raises(ConfigError, match="needs --weights-path"):
        BenchConfig("table1", representation="file")


def test_suites_cover_the_paper_and_default_to_its_statistics() -> None:
    config = resolve(BenchConfig("table1"))
    assert config.budget.seeds == 3 and config.budget.episodes == 50
    cells = SUITES.get("table1").cells("pretrain", 3)
    assert len(cells) == 5 * 4 * 3 and {c.task for c in cells} == {"push", "pick-place", "door-open", "dial-turn"}
    scaling = SUITES.get("scaling").cells("pretrain", 1)
    assert sorted({c.demos for c in scaling}) == [50, 100, 200, 400, 600] and {c.method for c in scaling} == {
        "lmls",
        "bc",
        "ibc",
    }
    ablation = SUITES.get("ablation").cells("pretrain", 1)
    assert {(c.method, c.representation) for c in ablation} == {
        ("lmls", "pretrain"),
        ("lmls-nodyn", "pretrain"),
        ("distance-only", "pretrain"),
        ("lmls", "random"),
    }


# What write_report reads of a results record besides its runs and aggregates.
REPORT_BASE = {
    "machine": {"platform": "test", "cpus": 2},
    "wall_seconds": 60.0,
    "peak_rss_mb": 500.0,
    "config": {"representation": "pretrain", "image_size": 128, "pool_grid": 4, "stride": 2, "seeds": 1}
    | {"episodes": 20, "max_steps": 150},
}


def test_paper_rates_compare_like_with_like() -> None:
    assert paper_rate("push", "lmls", 100) == 85 and paper_rate("push", "iql", 100) == 65  # Table 1, 100 demos
    assert paper_rate("pick-place", "lmls", 100) == 10 and paper_rate("pick-place", "ibc", 400) == 30  # Table 2
    assert paper_rate("pick-place", "iql", 100) is None and paper_rate("pick-place", "iql", 400) == 45
    assert paper_rate("door-open", "bc", 100) == 40 and paper_rate("door-open", "bc", 400) is None


def test_tables_follow_the_papers_layout(tmp_path: Path) -> None:
    def row(method: str, task: str, successes: int, representation: str = "pretrain", **extra: object) -> dict:
        return {
            "method": method,
            "task": task,
            "demos": 100,
            "representation": representation,
            "seeds": [0],
            "rule": "success_end",
            "per_seed": [successes],
            "per_seed_any": [successes + 1],
            "episodes": 20,
            "successes": successes,
            "rate": successes / 20,
            "ci95": [0.1, 0.5],
            "success_any": successes + 1,
            "rate_any": (successes + 1) / 20,
            "ci95_any": [0.2, 0.6],
            "seed_rate_mean": successes / 20,
            "seed_rate_std": 0.0,
            **extra,
        }

    base = REPORT_BASE | {"finished_cells": 3}
    write_report(tmp_path, {**base, "suite": "table1", "aggregates": [row("lmls", "push", 9), row("bc", "push", 4)]})
    tables = (tmp_path / "tables.md").read_text()
    assert "human-like" not in tables
    mixed = base | {"config": base["config"] | {"demonstrators": "mixed"}}
    write_report(tmp_path, {**mixed, "suite": "table1", "aggregates": [row("lmls", "push", 9)]})
    assert "own demonstrations by human-like demonstrators" in (tmp_path / "tables.md").read_text()
    assert "last epoch" not in tables
    last = base | {"config": base["config"] | {"checkpoint": "last"}}
    write_report(tmp_path, {**last, "suite": "table1", "aggregates": [row("lmls", "push", 9)]})
    assert "every run evaluated at its last epoch" in (tmp_path / "tables.md").read_text()
    seeded = row("lmls", "pick-place", 9) | {"seeds": [0, 1], "per_seed": [4, 5], "episodes": 40}
    aggregates = [row("lmls", "push", 9), row("bc", "push", 4), seeded, row("iql", "pick-place", 2)]
    write_report(tmp_path, {**base, "suite": "table1", "aggregates": aggregates})
    tables = (tmp_path / "tables.md").read_text()
    assert "| Pushing | 45% (10–50) (85%) | 20% (10–50) (70%) | — (70%) | — (65%) | — (—) |" in tables
    # the paper's pick-place row is at 400 demonstrations: its rate at 100 (Table 2) is given beside it, where known
    pick_place = "| Pick and Place | 45% (10–50) (60% at 400 demos, 10% at 100) | — (30% at 400 demos, 10% at 100) |"
    assert pick_place in tables
    assert "10% (10–50) (45% at 400 demos) |" in tables
    assert (tmp_path / "per_task.png").stat().st_size > 0
    assert "| LMLS | push | 100 | pretrain | 1 | 9 of 20 | 45% | 10–50% | 10 of 20 | 50% | 20–60% |" in tables
    sides = {"left": 5, "right": 4, "neither": 11, "goal_side": 6}
    write_report(tmp_path, {**base, "suite": "multimodal", "aggregates": [row("bc", "obstacle-push", 2, sides=sides)]})
    assert "| BC | 10% (10–50) (0%) | 5 / 4 / 11 | 6 |" in (tmp_path / "tables.md").read_text()
    ablation = [row("lmls", "push", 9), row("lmls", "push", 5, "random"), row("distance-only", "push", 3)]
    write_report(tmp_path, {**base, "suite": "ablation", "aggregates": ablation})
    assert (
        "| Pushing | 45% (10–50) (90%) | 25% (10–50) (40%) | — (60%) | 15% (10–50) (60%) |"
        in (tmp_path / "tables.md").read_text()
    )
    # scaling: a curve over demo counts beside a method with one run (drawn as an error bar, not a band)
    scaling = [row("lmls", "push", 9) | {"demos": d} for d in (50, 100)] + [row("bc", "push", 4)]
    write_report(tmp_path, {**base, "suite": "scaling", "aggregates": scaling})
    assert "| 50 | 45% (10–50) (70%) | — (50%) | — (40%) |" in (tmp_path / "tables.md").read_text()
    assert (tmp_path / "success_vs_demos.png").stat().st_size > 0
    # runs made before success_end was recorded report success_any, marked so
    old = row("lmls", "push", 9) | {"rule": "success_any", "rate": 0.5, "per_seed": [10]}
    write_report(tmp_path, {**base, "suite": "table1", "aggregates": [old]})
    tables = (tmp_path / "tables.md").read_text()
    assert "| Pushing | 50% (10–50) any (85%) |" in tables and "| 1 | not recorded | — | — | 10 of 20 |" in tables
    comparison = {"task": "push", "demos": 100, "representation": "pretrain", "method": "lmls", "versus": "bc"}
    comparison |= {"difference": 0.25, "ci95": [0.05, 0.45], "verdict": "better", "seeds": [1, 1], "starts": 20}
    write_report(tmp_path, {**base, "suite": "table1", "aggregates": [old], "comparisons": [comparison]})
    assert "| push | 100 | pretrain | BC | +25 | +5 to +45 | LMLS better |" in (tmp_path / "tables.md").read_text()


def test_runs_of_one_group_on_different_files_are_listed(tmp_path: Path) -> None:
    def run(method: str, seed: int, trunk: str | None, data: str = "d1", demos: int = 600) -> dict:
        return {
            "method": method,
            "task": "push",
            "demos": demos,
            "representation": "pretrain",
            "seed": seed,
            "dataset_digest": {"data": data, "videos": "v1"},
            **({"trunk_digest": trunk} if trunk else {}),  # None: a run from before trunk_digest
        }

    same = [run("lmls", 0, None), run("lmls", 1, "t1"), run("bc", 0, "t1"), run("ibc", 0, "t1")]
    assert differing_inputs(same) == []  # a missing digest is not a difference
    rebuilt = [*same, run("bc", 1, "t2")]
    assert differing_inputs(rebuilt) == [
        "trunk of push, pretrain: t1 (3 runs: bc 600 s0, ibc 600 s0, lmls 600 s1); t2 (1 run: bc 600 s1)"
    ]
    assert differing_inputs([*same, run("bc", 2, "t1", data="d2")]) == [
        "dataset of push, 600 demos: d1/v1 (4 runs: bc pretrain s0, ibc pretrain s0, lmls pretrain s0, "
        "lmls pretrain s1); d2/v1 (1 run: bc pretrain s2)"
    ]
    assert differing_inputs([*same, run("bc", 2, "t1", data="d2", demos=400)]) == []  # another count: another dataset
    record = REPORT_BASE | {"suite": "scaling", "finished_cells": 5, "runs": rebuilt, "aggregates": []}
    write_report(tmp_path, record)
    tables = (tmp_path / "tables.md").read_text()
    assert "## Inputs that differ between runs" in tables and "\n- trunk of push, pretrain: t1 (3 runs" in tables
    write_report(tmp_path, record | {"runs": same})
    assert "Inputs that differ" not in (tmp_path / "tables.md").read_text()


def test_the_report_lists_each_runs_stop_test_and_its_val_counts(tmp_path: Path) -> None:
    stop = {"rule": "val", "stop_distance": -0.93, "stop_patience": 5, "stop_rise": None}
    stop |= {"val_success_end_without_stop": 25, "val_success_end_with_stop": 35, "val_episodes": 50}
    runs = [
        {"method": "lmls", "task": "push", "demos": 100, "representation": "pretrain", "seed": 0, "stop_rule": stop}
    ]
    runs.append({"method": "bc", "task": "push", "demos": 100, "representation": "pretrain", "seed": 0})
    write_report(tmp_path, REPORT_BASE | {"suite": "table1", "finished_cells": 2, "runs": runs, "aggregates": []})
    tables = (tmp_path / "tables.md").read_text()
    assert "## Stop tests chosen on the val starts" in tables
    test = "`--planner.stop-distance -0.93 --planner.stop-patience 5`"
    row = f"| LMLS | push | 100 | pretrain | 0 | {test} | 25 / 35 / — of 50 |"  # made before held-out counts
    assert row in tables and "| BC | push | 100 | pretrain | 0 |" not in tables
    runs[0]["stop_rule"] = stop | {"val_success_end_held_out": 31}
    write_report(tmp_path, REPORT_BASE | {"suite": "table1", "finished_cells": 2, "runs": runs, "aggregates": []})
    assert f"| {test} | 25 / 35 / 31 of 50 |" in (tmp_path / "tables.md").read_text()
    write_report(tmp_path, REPORT_BASE | {"suite": "table1", "finished_cells": 1, "runs": runs[1:], "aggregates": []})
    assert "Stop tests" not in (tmp_path / "tables.md").read_text()


def test_two_invocations_filling_one_folder_keep_each_others_runs(tmp_path: Path, monkeypatch) -> None:

    monkeypatch.setattr(cell_stages, "dataset", lambda config, task, demos: tmp_path / task)
    monkeypatch.setattr(cell_stages, "train", lambda config, cell, dataset: (tmp_path / cell.method, 0))
    monkeypatch.setattr(cell_stages, "trunk", lambda config, cell: (TrunkWeights.RANDOM, None))  # nothing to pre-train
    monkeypatch.setattr("lmls.data.inspect.digest", lambda root: {"data": "stub", "videos": "stub"})  # no dataset

    def evaluate(resolved: bench.Bench, cell: Cell, checkpoint: Path) -> dict:
        if cell.method == "lmls":  # meanwhile a second invocation (the bc slice) records its run in the folder
            run_bench(replace(resolved.config, methods=("bc",)))
        return fake_evaluation({"lmls": 3, "bc": 1}[cell.method], 4, tmp_path / "eval")

    monkeypatch.setattr(cell_stages, "evaluate", evaluate)
    config = BenchConfig("table1", out=tmp_path / "results", tasks=("push",), methods=("lmls",), seeds=1)
    run_bench(replace(config, progress=False))
    record = json.loads((tmp_path / "results" / "results.json").read_text())
    assert sorted((r["method"], r["success_end"]) for r in record["runs"]) == [("bc", 1), ("lmls", 3)]
    assert record["finished_cells"] == 2 and record["suite_cells"] == 5 * 4 * 3  # the suite's default 3 seeds


def test_a_run_on_a_trunk_rebuilt_differently_is_warned_about(tmp_path: Path, monkeypatch, caplog) -> None:

    def trunk(config: BenchConfig, cell: bench.Cell) -> tuple[TrunkWeights, Path]:
        path = tmp_path / f"trunk-s{cell.seed}.safetensors"  # seed 1's cell finds a trunk rebuilt elsewhere
        path.write_bytes(b"rebuilt" if cell.seed == 1 else b"first")
        return TrunkWeights.LMLS, path

    monkeypatch.setattr(cell_stages, "dataset", lambda config, task, demos: tmp_path / task)
    monkeypatch.setattr(cell_stages, "train", lambda config, cell, dataset: (tmp_path / f"{cell.method}{cell.seed}", 0))
    monkeypatch.setattr(cell_stages, "trunk", trunk)
    monkeypatch.setattr("lmls.data.inspect.digest", lambda root: {"data": "stub", "videos": "stub"})
    evaluation = fake_evaluation(1, 4, tmp_path / "eval")
    monkeypatch.setattr(cell_stages, "evaluate", lambda config, cell, checkpoint: evaluation)
    caplog.set_level(logging.WARNING, logger="lmls.evaluation.bench")
    config = BenchConfig("table1", out=tmp_path / "results", tasks=("push",), methods=("bc",), seeds=2)
    run_bench(replace(config, progress=False))
    warned = [r.getMessage() for r in caplog.records if "different digests" in r.getMessage()]
    assert len(warned) == 1 and "trunk of push, pretrain" in warned[0] and "(1 run: bc 100 s1)" in warned[0]
    assert (
        "bc 100 s1" in (tmp_path / "results" / "tables.md").read_text().split("## Inputs that differ between runs")[1]
    )


def test_a_resumed_run_reports_the_epoch_it_went_on_from(tmp_path: Path, monkeypatch) -> None:
    def killed(self, train_config) -> None:
        out = train_config.run.out
        (out / "checkpoints" / "last").mkdir(parents=True)
        (out / "checkpoints" / "last" / "config.json").write_text(json.dumps({"epoch": 2, "gripper_constant": None}))
        raise RuntimeError("killed after its second epoch")

    def rest(self, train_config) -> None:
        last = train_config.run.out / "checkpoints" / "last" / "config.json"
        last.write_text(json.dumps({"epoch": train_config.optim.epochs, "gripper_constant": None}))

    def never(self, train_config) -> None:
        raise AssertionError("a finished run is trained again")

    from lmls.methods import Method

    monkeypatch.setattr(cell_stages, "trunk", lambda config, cell: (TrunkWeights.RANDOM, None))
    config = resolve(BenchConfig("scaling", work=tmp_path / "work", bc_epochs=5, progress=False))
    cell, dataset = Cell("bc", "push", 50, "random", 0), tmp_path / "push-correct-50"
    monkeypatch.setattr(Method, "train", killed)
    with pytest.raises(RuntimeError, match="killed"):
        cell_stages.train(config, cell, dataset)
    monkeypatch.setattr(Method, "train", rest)
    checkpoint, reached = cell_stages.train(config, cell, dataset)
    assert reached == 2 and json.loads((checkpoint / "config.json").read_text())["epoch"] == 5
    monkeypatch.setattr(Method, "train", never)
    assert cell_stages.train(config, cell, dataset) == (checkpoint, 5)  # reused whole: nothing left to train


def test_a_finished_run_from_before_the_gripper_rule_is_trained_again(tmp_path: Path, monkeypatch) -> None:
    trained = []

    def train(self, train_config) -> None:
        trained.append(train_config.run.out)
        (train_config.run.out / "checkpoints" / "last").mkdir(parents=True)
        record = {"epoch": train_config.optim.epochs, "gripper_trained": True, "gripper_constant": 1}
        (train_config.run.out / "checkpoints" / "last" / "config.json").write_text(json.dumps(record))

    from lmls.methods import Method

    monkeypatch.setattr(cell_stages, "trunk", lambda config, cell: (TrunkWeights.RANDOM, None))
    monkeypatch.setattr(Method, "train", train)
    config = resolve(BenchConfig("scaling", work=tmp_path / "work", bc_epochs=5, progress=False))
    cell, dataset = Cell("bc", "door-open", 50, "random", 0), tmp_path / "door-open-50"
    checkpoint, _ = cell_stages.train(config, cell, dataset)
    old = {"epoch": 5, "gripper_trained": True}  # finished, written before runs recorded gripper_constant
    (checkpoint / "config.json").write_text(json.dumps(old))
    (checkpoint / "stale").write_text("")
    assert cell_stages.train(config, cell, dataset) == (checkpoint, 0) and len(trained) == 2
    assert json.loads((checkpoint / "config.json").read_text())["gripper_constant"] == 1
    assert not (checkpoint / "stale").exists()  # trained from scratch, not on top of the old folder
    assert cell_stages.train(config, cell, dataset) == (checkpoint, 5) and len(trained) == 2  # now kept
    untrained = {"epoch": 5, "gripper_trained": False}  # no labelled frames: no gripper to decide, kept
    (checkpoint / "config.json").write_text(json.dumps(untrained))
    assert cell_stages.train(config, cell, dataset) == (checkpoint, 5) and len(trained) == 2


def test_a_finished_run_from_before_the_gripper_rule_is_kept_where_its_frames_carry_both_states(
    tmp_path: Path, monkeypatch
) -> None:
    from lmls.methods import Method

    from conftest import make_episode, write_dataset

    trained = []

    def train_old(self, train_config) -> None:  # a finished run as lmls wrote it before gripper_constant
        trained.append(train_config.run.out)
        (train_config.run.out / "checkpoints" / "last").mkdir(parents=True)
        record = {"epoch": train_config.optim.epochs, "gripper_trained": True}
        (train_config.run.out / "checkpoints" / "last" / "config.json").write_text(json.dumps(record))

    monkeypatch.setattr(cell_stages, "trunk", lambda config, cell: (TrunkWeights.RANDOM, None))
    monkeypatch.setattr(Method, "train", train_old)
    config = resolve(BenchConfig("scaling", work=tmp_path / "work", bc_epochs=5, progress=False))
    cell = Cell("bc", "pick-place", 50, "random", 0)
    # every episode opens then closes: a run trained today records gripper_constant None and lets G decide
    dataset = write_dataset(tmp_path / "pick-place-50", [make_episode(12, seed=s) for s in range(4)])
    checkpoint, _ = cell_stages.train(config, cell, dataset)
    assert cell_stages.train(config, cell, dataset) == (checkpoint, 5) and len(trained) == 1
    closed = [replace(make_episode(12, seed=s), gripper_labels=np.ones(12, np.int64)) for s in range(4)]
    write_dataset(tmp_path / "closed" / dataset.name, closed)
    checkpoint, _ = cell_stages.train(config, cell, tmp_path / "closed" / dataset.name)
    assert cell_stages.train(config, cell, tmp_path / "closed" / dataset.name) == (checkpoint, 0)
    assert len(trained) == 3  # one state throughout: today's run would hold it, so the old one is trained again


def test_an_evaluation_of_a_checkpoint_written_again_is_run_again(tmp_path: Path, monkeypatch) -> None:
    import os

    from lmls.evaluation import stages
    from lmls.evaluation.config import EvalConfig

    runs = []

    def evaluate(config: EvalConfig) -> None:
        runs.append(checkpoint_digest(config.checkpoint))
        config.out.mkdir(parents=True)
        info = {"config": config_to_dict(config), "checkpoint_digest": checkpoint_digest(config.checkpoint)}
        (config.out / "eval_info.json").write_text(json.dumps(info, default=str))

    monkeypatch.setattr("lmls.evaluation.rollout.evaluate", evaluate)
    checkpoint = tmp_path / "run" / "checkpoints" / "epoch-0005"
    checkpoint.mkdir(parents=True)
    (checkpoint / "config.json").write_text(json.dumps({"model": {}, "method": "bc"}))
    (checkpoint / "model.safetensors").write_bytes(b"weights")
    config = EvalConfig(checkpoint=checkpoint, task="push", episodes=2, out=tmp_path / "eval", progress=False)
    stages.evaluate_stage(config)
    stages.evaluate_stage(config)
    assert len(runs) == 1  # the same checkpoint: kept
    (checkpoint / "model.safetensors").write_bytes(b"other weights")  # trained again at the same path
    stages.evaluate_stage(config)
    assert len(runs) == 2 and runs[0] != runs[1]
    # an evaluation that predates the digest is kept unless the checkpoint is newer than it
    saved = config.out / "eval_info.json"
    saved.write_text(json.dumps({"config": json.loads(saved.read_text())["config"]}))
    os.utime(checkpoint / "config.json", (saved.stat().st_mtime - 60,) * 2)
    stages.evaluate_stage(config)
    assert len(runs) == 2
    os.utime(checkpoint / "config.json", (saved.stat().st_mtime + 60,) * 2)
    stages.evaluate_stage(config)
    assert len(runs) == 3


def test_every_suite_method_is_one_registry_entry_that_trains_or_evaluates_a_trained_one() -> None:
    """The bench, lmls train and lmls eval read one registry: every suite's method is in it, and a method
    that trains nothing evaluates a method that does, with a controller lmls eval knows."""
    from lmls.control.loading import CONTROLLERS
    from lmls.methods import METHODS, trainable_methods

    used = {cell.method for name in SUITES for cell in SUITES.get(name).cells("pretrain", 1)}
    assert used <= set(METHODS)
    for name in METHODS:
        entry = METHODS.get(name)
        assert (entry.config is None) == (entry.evaluates is not None), name
        if entry.evaluates is not None:
            assert entry.evaluates in trainable_methods() and entry.controller in CONTROLLERS
        else:
            assert entry.config.method in CONTROLLERS and all(isinstance(f, str) for f in entry.budget.values())
            assert all(f in BenchConfig.__dataclass_fields__ for f in entry.budget.values())


def test_plan_lists_the_cells_left_with_estimates_from_the_folders_runs_and_runs_nothing(tmp_path: Path) -> None:
    out = tmp_path / "results"
    config = BenchConfig("scaling", out=out, tasks=("push",), methods=("lmls", "bc"), demos=(100, 200), seeds=2)
    assert plan_bench(config).splitlines()[0] == f"scaling: 8 cells to run into {out} (it records 0)"
    assert not out.exists()  # planning a folder that does not exist yet creates nothing

    def run(method: str, demos: int, seed: int, seconds: float) -> dict:
        return {"method": method, "task": "push", "demos": demos, "representation": "pretrain", "seed": seed} | {
            "cell_seconds": seconds
        }

    _check_folder(out, resolve(config))
    saved = (out / "bench_config.json").read_text()
    runs = [run("lmls", 100, 0, 600.0), run("lmls", 100, 1, 1200.0), run("bc", 100, 0, 0.2)]  # bc reused: no time
    runs.append(run("lmls", 50, 0, 60.0))  # not the recorded count nearest 200 demos: it does not count there
    runs.append(run("bc", 50, 1, 60.0) | {"resumed_from_epoch": 190})  # timed only after a resume: not counted
    runs.append(run("bc", 50, 0, 600.0) | {"eval_seconds": 300.0})  # the evaluation does not grow with the data
    (out / "results.json").write_text(json.dumps({"runs": runs}))
    lines = plan_bench(config).splitlines()
    assert lines[0] == f"scaling: 5 cells to run into {out} (it records 6)"
    rows = [line.split() for line in lines[2:-1]]
    assert [(r[1], r[2], r[4], r[5]) for r in rows] == [
        ("100", "bc", "1", "15"),  # the 50-demo run's 300 s of training, doubled, and its 300 s of evaluation
        ("200", "lmls", "0", "30"),  # the median 900 s of the 100-demo runs (the nearest), doubled for twice the data
        ("200", "lmls", "1", "30"),
        ("200", "bc", "0", "25"),  # 300 s of training times 4, and the same evaluation
        ("200", "bc", "1", "25"),
    ]
    assert lines[-1] == "about 2.1 h of the recorded runs' machine"
    runs[-1].pop("eval_seconds")  # a run from before evaluations were timed: all of it grows with the data
    (out / "results.json").write_text(json.dumps({"runs": runs}))
    assert [line.split()[5] for line in plan_bench(config).splitlines()[2:-1]] == ["20", "30", "30", "40", "40"]
    (out / "results.json").write_text(json.dumps({"runs": runs[:-1]}))  # bc's timed run gone, its resumed one kept
    assert (
        plan_bench(config).splitlines()[-1]
        == "about 1.0 h of the recorded runs' machine; 3 cells have no recorded run of their method to go by"
    )
    assert (out / "bench_config.json").read_text() == saved and sorted(p.name for p in out.iterdir()) == [
        ".lock",
        "bench_config.json",
        "results.json",
    ]
    with pytest.raises(ConfigError, match="these results were made with episodes=50 \\(now 5\\)"):
        plan_bench(replace(config, episodes=5))


@pytest.mark.slow  # two smoke cells as real job processes: about a minute
def test_bench_cells_run_as_submitit_jobs_into_one_folder(tmp_path: Path) -> None:
    import os

    from lmls.evaluation.bench_launcher import SubmititConfig, launch

    jobs = tmp_path / "jobs"
    config = BenchConfig(
        "smoke",
        out=tmp_path / "results",
        work=tmp_path / "work",
        tasks=("push",),
        methods=("lmls", "bc"),
        representations=("pretrain",),
        progress=False,
        launcher="submitit",
        submitit=SubmititConfig(submitit_folder=jobs, cluster="local", cpus_per_task=1),
    )
    out = launch(config)
    record = json.loads((out / "results.json").read_text())
    assert sorted(r["method"] for r in record["runs"]) == ["bc", "lmls"] and record["finished_cells"] == 2
    for run in record["runs"]:
        assert run["episodes"] == 2 and Path(run["eval_dir"], "eval_info.json").is_file()
    assert "| BC | push | 4 | pretrain | 1 | " in (out / "tables.md").read_text()
    # each cell ran in a process of its own, which submitit logged
    results = sorted(jobs.glob("*_result.pkl"))
    assert len(results) == 2 and all(p.name.split("_")[0] != str(os.getpid()) for p in results)
    # the stages both cells share were made once, under their locks: one dataset, one trunk, nothing half-made
    made = sorted(p.name for p in (tmp_path / "work" / "data").iterdir() if not p.name.startswith("."))
    tasks = ["dial-turn-1", "door-open-1", "pick-place-1", "push-correct-4"]  # the cells' data and the trunk's
    assert made == [f"{task}-32px-tilt15" for task in tasks]
    assert not list((tmp_path / "work").rglob("*.partial-*"))
    # a second launch finds every cell recorded and submits nothing
    before = sorted(jobs.iterdir())
    assert json.loads((launch(config) / "results.json").read_text())["runs"] == record["runs"]
    assert sorted(jobs.iterdir()) == before


def test_a_cell_whose_job_fails_is_named_and_the_others_kept(tmp_path: Path, monkeypatch) -> None:
    from lmls.errors import LmlsError
    from lmls.evaluation.bench_launcher import SubmititConfig, launch

    def run_cell(cell_config: BenchConfig) -> str:
        if cell_config.methods == ("bc",):
            raise ConfigError("the cluster lost this one")
        return str(run_bench(cell_config))

    monkeypatch.setattr("lmls.evaluation.bench_launcher.run_cell", run_cell)
    monkeypatch.setattr(cell_stages, "dataset", lambda config, task, demos: tmp_path / task)
    monkeypatch.setattr(cell_stages, "train", lambda config, cell, dataset: (tmp_path / f"{cell.method}", 0))
    monkeypatch.setattr(cell_stages, "trunk", lambda config, cell: (TrunkWeights.RANDOM, None))
    monkeypatch.setattr("lmls.data.inspect.digest", lambda root: {"data": "stub", "videos": "stub"})
    monkeypatch.setattr(cell_stages, "evaluate", lambda config, cell, checkpoint: fake_evaluation(1, 4, tmp_path / "e"))
    config = BenchConfig(
        "table1",
        out=tmp_path / "results",
        tasks=("push",),
        methods=("lmls", "bc"),
        seeds=1,
        progress=False,
        launcher="submitit",
        submitit=SubmititConfig(submitit_folder=tmp_path / "jobs", cluster="debug"),  # in this process
    )
    with pytest.raises(LmlsError, match=r"1 of 2 cells failed, their logs in .*jobs: bc push 100 pretrain s0 \(job "):
        launch(config)
    runs = json.loads((tmp_path / "results" / "results.json").read_text())["runs"]
    assert [r["method"] for r in runs] == ["lmls"]  # the cell that ran is recorded


def test_processes_sharing_a_stage_make_it_once(tmp_path: Path, monkeypatch) -> None:
    import threading
    import time

    from lmls.evaluation import stages
    from lmls.sources.collect import CollectConfig

    calls = []

    def collect(config: CollectConfig) -> None:  # a slow collection, long enough for the other to arrive
        calls.append(threading.get_ident())
        time.sleep(0.3)
        (config.out / "meta").mkdir(parents=True)
        (config.out / "meta" / "info.json").write_text("{}")
        record = {"config": config_to_dict(config)}
        (config.out / "meta" / "lmls_config.json").write_text(json.dumps(record, default=str))

    monkeypatch.setattr("lmls.sources.collect.collect", collect)
    config = CollectConfig(task="push", episodes=2, out=tmp_path / "data", progress=False)
    threads = [threading.Thread(target=stages.collect_stage, args=(config,)) for _ in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(calls) == 1  # the first made it; the others waited on its lock, then found it made


def test_the_submitit_launcher_without_its_extra_names_it(tmp_path: Path, monkeypatch) -> None:
    import sys

    from lmls.evaluation.bench_launcher import launch

    monkeypatch.setitem(sys.modules, "submitit", None)  # as if submitit were not installed
    config = BenchConfig("smoke", out=tmp_path / "results", work=tmp_path / "work", launcher="submitit")
    with pytest.raises(ConfigError, match=r"--launcher submitit needs submitit .*lmls\[cluster\]"):
        launch(config)
    assert not (tmp_path / "work").exists() and not (tmp_path / "results").exists()


def test_the_checkpoint_option_evaluates_the_last_epoch_and_keeps_a_folder_to_one_rule(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--checkpoint last evaluates the run's last epoch where best would evaluate checkpoints/best; a folder
    made before the option holds best-epoch runs (the report's line: test_tables_follow_the_papers_layout)."""
    from lmls.config_io import flat_config
    from lmls.evaluation.stages import train_stage
    from lmls.training.config import LMLSConfig

    run = tmp_path / "run"
    config = flat_config(LMLSConfig, dataset=tmp_path / "data", out=run, epochs=3)
    for name, epoch in (("epoch-0003", 3), ("best", 1)):
        (run / "checkpoints" / name).mkdir(parents=True)
        saved = {"epoch": epoch, "method": "lmls", "gripper_constant": None}
        (run / "checkpoints" / name / "config.json").write_text(json.dumps(saved))
        (run / "checkpoints" / name / "model.safetensors").write_bytes(b"")
    (run / "checkpoints" / "last").symlink_to("epoch-0003")
    assert train_stage(config) == (run / "checkpoints" / "best", 3)  # finished: nothing is trained
    assert train_stage(config, checkpoint="last") == (run / "checkpoints" / "last", 3)

    asked: list[str] = []

    def train_stage_spy(config: object, checkpoint: str) -> tuple[Path, int]:
        asked.append(checkpoint)
        return run, 0

    monkeypatch.setattr("lmls.evaluation.stages.train_stage", train_stage_spy)
    monkeypatch.setattr("lmls.evaluation.stages.collect_stage", lambda c: c.out)  # the trunk's data
    monkeypatch.setattr("lmls.evaluation.stages.pretrain_stage", lambda c: None)
    for rule in ("best", "last"):
        bench_config = BenchConfig("table1", out=tmp_path / "results", work=tmp_path / "work", checkpoint=rule)
        cell_stages.train(resolve(bench_config), Cell("lmls", "push", 100, "pretrain", 0), tmp_path / "data")
    assert asked == ["best", "last"]
    with pytest.raises(ConfigError, match="checkpoint must be best or last"):
        BenchConfig("smoke", checkpoint="first")
    plain = resolve(BenchConfig("smoke", work=tmp_path / "work"))
    out = _folder_before(tmp_path / "old", plain, "checkpoint")
    _check_folder(out, plain)  # a folder that predates the option evaluated each run's best epoch
    with pytest.raises(ConfigError, match=r"checkpoint='best' \(now 'last'\)"):
        _check_folder(out, resolve(BenchConfig("smoke", work=tmp_path / "work", checkpoint="last")))
