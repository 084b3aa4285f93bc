"""Tables and plots of a bench run, in the layout of the paper's Tables 1-3 and the multimodal result.

A cell is a group's headline success: success_end (solved at the episode's last step) as the mean of its
seeds' rates, with a 95% interval from a hierarchical bootstrap over seeds and episodes
(`lmls.evaluation.statistics`); the paper's own number (real robot, 20 trials) sits beside it where the paper
reports one. "Every group" lists per-seed counts and success_any beside it; "Paired comparisons" gives LMLS
minus each method on the same starts and goals, and calls a difference only where its interval excludes zero.
Plots: success against demonstrations with interval bands (where a suite varies the demos) and per-task bars.
"""

from __future__ import annotations

from pathlib import Path

from lmls.atomic import replaced, write_text

__all__ = ["PAPER", "PAPER_TABLE1_DEMOS", "differing_inputs", "paper_rate", "task_bars", "write_report"]

TASK_NAMES = {
    "push": "Pushing",
    "pick-place": "Pick and Place",
    "door-open": "Door Opening",
    "dial-turn": "Knob Turning (dial-turn)",
    "obstacle-push": "Obstacle push (multimodal)",
}
METHOD_NAMES = {
    "lmls": "LMLS",
    "lmls-nodyn": "LMLS, no dynamics loss",
    "distance-only": "distance only (no F)",
    "bc": "BC",
    "ibc": "IBC",
    "iql": "IQL",
    "random": "random actions",
}

# The paper's success rates (%), real robot: Table 1, Table 2 (scaling), Table 3 (ablation), Sec. 4.3.
PAPER: dict[str, dict] = {
    "table1": {
        "push": {"lmls": 85, "bc": 70, "ibc": 70, "iql": 65},
        "pick-place": {"lmls": 60, "bc": 30, "ibc": 30, "iql": 45},
        "door-open": {"lmls": 55, "bc": 40, "ibc": 45, "iql": 50},
        "dial-turn": {"lmls": 40, "bc": 20, "ibc": 20, "iql": 35},
    },
    "scaling": {
        "push": {50: (70, 50, 40), 100: (85, 70, 70), 200: (90, 80, 100), 400: (100, 100, 100), 600: (100, 100, 100)},
        "pick-place": {50: (0, 0, 0), 100: (10, 10, 0), 200: (20, 20, 10), 400: (60, 30, 30), 600: (70, 50, 40)},
    },
    "ablation": {
        "push": (90, 40, 60),
        "pick-place": (60, 40, 35),
        "door-open": (55, 45, 50),
        "dial-turn": (40, 15, 40),
    },
    "multimodal": {"lmls": 95, "bc": 0, "iql": 90},
}
PAPER_TABLE1_DEMOS = {"push": 100, "pick-place": 400, "door-open": 100, "dial-turn": 100}
"""Demonstrations behind each row of the paper's Table 1 (its pick-place row is at 400, Table 2's count)."""
_SCALING_METHODS = ("lmls", "bc", "ibc")  # the order of PAPER["scaling"]'s numbers


def paper_rate(task: str, method: str, demos: int) -> int | None:
    """The paper's rate (%) for `method` on `task` at `demos` demonstrations: Table 2's where it has that count,
    else Table 1's if its row is at that count, else None."""
    scaling = PAPER["scaling"].get(task, {}).get(demos)
    if scaling is not None and method in _SCALING_METHODS:
        return scaling[_SCALING_METHODS.index(method)]
    if PAPER_TABLE1_DEMOS.get(task) == demos:
        return PAPER["table1"].get(task, {}).get(method)
    return None


def _cell(row: dict | None) -> str:
    if row is None:
        return "—"
    low, high = row["ci95"]
    rule = "" if row.get("rule", "success_end") == "success_end" else " any"  # folders made before success_end
    return f"{100 * row['rate']:.0f}% ({100 * low:.0f}–{100 * high:.0f}){rule}"


def _paper(value: int | None) -> str:
    return "—" if value is None else f"{value}%"


def _paper_table1(task: str, method: str, demos: int) -> str:
    """The paper's Table 1 rate, and where its row has another demonstration count, its rate at `demos` too."""
    table1 = _paper(PAPER["table1"][task].get(method))
    if PAPER_TABLE1_DEMOS[task] == demos or table1 == "—":
        return table1
    at = paper_rate(task, method, demos)
    return f"{table1} at {PAPER_TABLE1_DEMOS[task]} demos" + ("" if at is None else f", {at}% at {demos}")


def _find(rows: list[dict], **match: object) -> dict | None:
    for row in rows:
        if all(row[k] == v for k, v in match.items()):
            return row
    return None


def _main_representation(rows: list[dict], record: dict) -> str:
    return str(record["config"]["representation"])


def _table1(rows: list[dict], record: dict) -> list[str]:
    rep = _main_representation(rows, record)
    methods = ["lmls", "bc", "ibc", "iql", "random"]
    lines = [
        "| task | " + " | ".join(f"{METHOD_NAMES[m]} (paper)" for m in methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for task in PAPER["table1"]:
        cells = []
        for m in methods:
            row = _find(rows, method=m, task=task, representation=rep)
            cells.append(f"{_cell(row)} ({_paper_table1(task, m, row['demos'] if row else 100)})")
        lines.append(f"| {TASK_NAMES[task]} | " + " | ".join(cells) + " |")
    return lines


def _scaling(rows: list[dict], record: dict) -> list[str]:
    rep = _main_representation(rows, record)
    methods = ["lmls", "bc", "ibc"]
    lines = []
    for task, paper in PAPER["scaling"].items():
        lines += [
            f"**{TASK_NAMES[task]}**",
            "",
            "| demos | " + " | ".join(f"{METHOD_NAMES[m]} (paper)" for m in methods) + " |",
            "|---|" + "---|" * len(methods),
        ]
        for demos, numbers in paper.items():
            cells = [
                f"{_cell(_find(rows, method=m, task=task, demos=demos, representation=rep))} ({numbers[i]}%)"
                for i, m in enumerate(methods)
            ]
            lines.append(f"| {demos} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _ablation(rows: list[dict], record: dict) -> list[str]:
    rep = _main_representation(rows, record)
    lines = [
        f"| task | LMLS, {rep} trunk (paper) | random-init trunk (paper: ImageNet) | no dynamics loss (paper: no "
        "dynamics) | distance only, no F (paper: no dynamics) |",
        "|---|---|---|---|---|",
    ]
    for task, (ours, weaker, nodyn) in PAPER["ablation"].items():
        cells = [
            f"{_cell(_find(rows, method='lmls', task=task, representation=rep))} ({ours}%)",
            f"{_cell(_find(rows, method='lmls', task=task, representation='random'))} ({weaker}%)",
            f"{_cell(_find(rows, method='lmls-nodyn', task=task, representation=rep))} ({nodyn}%)",
            f"{_cell(_find(rows, method='distance-only', task=task, representation=rep))} ({nodyn}%)",
        ]
        lines.append(f"| {TASK_NAMES[task]} | " + " | ".join(cells) + " |")
    return lines


def _multimodal(rows: list[dict], record: dict) -> list[str]:
    rep = _main_representation(rows, record)
    lines = [
        "| method | success (paper) | episodes passing left / right / neither | on the goal image's side |",
        "|---|---|---|---|",
    ]
    for method in ("lmls", "bc", "iql", "random"):
        row = _find(rows, method=method, task="obstacle-push", representation=rep)
        sides = row.get("sides") if row else None
        side_text = f"{sides['left']} / {sides['right']} / {sides['neither']}" if sides else "—"
        goal_side = f"{sides['goal_side']}" if sides and "goal_side" in sides else "—"  # older folders lack it
        paper = _paper(PAPER["multimodal"].get(method))
        lines.append(f"| {METHOD_NAMES[method]} | {_cell(row)} ({paper}) | {side_text} | {goal_side} |")
    return lines


_LAYOUTS = {"table1": _table1, "scaling": _scaling, "ablation": _ablation, "multimodal": _multimodal}


def _all_groups(rows: list[dict]) -> list[str]:
    lines = [
        "| method | task | demos | trunk | seeds | success_end per seed | success_end | 95% CI | "
        "success_any per seed | success_any | 95% CI |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: (r["task"], r["demos"], r["representation"], r["method"])):
        per_seed = r["episodes"] // max(1, len(r["seeds"]))
        ended = r.get("rule", "success_end") == "success_end"
        end = (
            f"{', '.join(map(str, r['per_seed']))} of {per_seed} | {100 * r['rate']:.0f}% | "
            f"{100 * r['ci95'][0]:.0f}–{100 * r['ci95'][1]:.0f}%"
            if ended
            else "not recorded | — | —"
        )
        anywhere = (
            f"{', '.join(map(str, r['per_seed_any']))} of {per_seed} | {100 * r['rate_any']:.0f}% | "
            f"{100 * r['ci95_any'][0]:.0f}–{100 * r['ci95_any'][1]:.0f}%"
        )
        lines.append(
            f"| {METHOD_NAMES.get(r['method'], r['method'])} | {r['task']} | {r['demos']} | {r['representation']} | "
            f"{len(r['seeds'])} | {end} | {anywhere} |"
        )
    return lines


def _comparisons(comparisons: list[dict]) -> list[str]:
    lines = [
        "| task | demos | trunk | LMLS minus | difference (points) | 95% CI | verdict |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in comparisons:
        low, high = c["ci95"]
        lines.append(
            f"| {c['task']} | {c['demos']} | {c['representation']} | {METHOD_NAMES.get(c['versus'], c['versus'])} | "
            f"{100 * c['difference']:+.0f} | {100 * low:+.0f} to {100 * high:+.0f} | "
            f"{'LMLS ' if c['verdict'] in ('better', 'worse', 'not distinguishable') else ''}{c['verdict']} |"
        )
    return lines


def differing_inputs(runs: list[dict]) -> list[str]:
    """One line for each group whose runs record more than one digest for what should be one input: a dataset
    (task, demos) or a trunk (task, representation). The folder holds one config, but a dataset re-collected
    or a trunk rebuilt from it on another machine (or by another version of lmls) need not be the same file:
    pre-training is bit-for-bit the same on some CPUs and not on others (floating-point kernels differ). Such
    a group's runs compared methods on equal recipes, not on one file. Runs that predate a digest are not
    counted; a digest's runs are named (method, what the group's key leaves out, seed) where they are few."""
    groups: dict[tuple[str, str], dict[str, list[str]]] = {}
    for run in runs:
        method, seed = run["method"], run["seed"]
        data = run.get("dataset_digest")
        if data:
            key = ("dataset", f"{run['task']}, {run['demos']} demos")
            label = f"{method} {run['representation']} s{seed}"
            groups.setdefault(key, {}).setdefault("/".join(data[k] for k in sorted(data)), []).append(label)
        if run.get("trunk_digest"):
            key = ("trunk", f"{run['task']}, {run['representation']}")
            label = f"{method} {run['demos']} s{seed}"
            groups.setdefault(key, {}).setdefault(run["trunk_digest"], []).append(label)

    def named(labels: list[str]) -> str:
        count = f"{len(labels)} run{'s' * (len(labels) > 1)}"
        return f"{count}: {', '.join(sorted(labels))}" if len(labels) <= 5 else count

    lines = []
    for (kind, name), digests in sorted(groups.items()):
        if len(digests) > 1:
            lines.append(f"{kind} of {name}: " + "; ".join(f"{d} ({named(v)})" for d, v in sorted(digests.items())))
    return lines


def _plots(out: Path, rows: list[dict], split: str) -> list[str]:
    """success_vs_demos.png where a task has several demonstration counts, and per_task.png: each method's rate at
    its largest count with its interval, each training seed's rate, and the paper's at the same count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    tasks = sorted({r["task"] for r in rows})
    varied = [t for t in tasks if len({r["demos"] for r in rows if r["task"] == t}) > 1]
    if varied:
        tasks_v = varied
        fig, axes = plt.subplots(1, len(tasks_v), figsize=(5 * len(tasks_v), 4), squeeze=False)
        for ax, task in zip(axes[0], tasks_v, strict=True):
            for key in sorted({(r["method"], r["representation"]) for r in rows if r["task"] == task}):
                series = sorted(
                    (r for r in rows if (r["method"], r["representation"]) == key and r["task"] == task),
                    key=lambda r: r["demos"],
                )
                demos = [r["demos"] for r in series]
                rates = [100 * r["rate"] for r in series]
                low, high = [100 * r["ci95"][0] for r in series], [100 * r["ci95"][1] for r in series]
                line = ax.plot(demos, rates, marker="o", label=f"{METHOD_NAMES[key[0]]} ({key[1]})")[0]
                ax.fill_between(demos, low, high, alpha=0.2, color=line.get_color())
                if len(series) == 1:  # a band needs two points: show a lone run's interval as a bar
                    ax.errorbar(
                        demos,
                        rates,
                        yerr=[[rates[0] - low[0]], [high[0] - rates[0]]],
                        capsize=3,
                        color=line.get_color(),
                    )
            ax.set(title=TASK_NAMES.get(task, task), xlabel="demonstrations", ylabel=_rate_label(rows, split))
            ax.set_ylim(0, 100)
            ax.legend(fontsize=8)
        fig.tight_layout()
        with replaced(out / "success_vs_demos.png") as partial:
            fig.savefig(partial, dpi=100)
        plt.close(fig)
        written.append("success_vs_demos.png")
    keys = sorted({(r["method"], r["representation"]) for r in rows})
    series = [
        (f"{METHOD_NAMES[m]} ({rep})", m, [r for r in rows if (r["method"], r["representation"]) == (m, rep)])
        for m, rep in keys
    ]
    task_bars(out / "per_task.png", series, split)
    written.append("per_task.png")
    return written


def _rate_label(rows: list[dict], split: str) -> str:
    rules = sorted({r.get("rule", "success_end") for r in rows})
    return f"{'/'.join(rules)}, {split} starts (%)"


def task_bars(path: Path, series: list[tuple[str, str, list[dict]]], split: str) -> None:
    """A bar chart of success per task: one bar per (label, method, aggregate rows) series at each task (its
    largest demonstration count), with its interval, each training seed's rate and the paper's at that count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for _, _, members in series for r in members]
    tasks = sorted({r["task"] for r in rows})
    fig, ax = plt.subplots(figsize=(max(6, 1.8 * len(tasks) * max(1, len(series)) / 2), 4))
    width = 0.8 / max(1, len(series))
    paper_drawn = seeds_drawn = False
    for i, (label, method, members) in enumerate(series):
        xs, ys, errors = [], [], [[], []]
        seed_xs, seed_ys, paper_xs, paper_ys = [], [], [], []
        for j, task in enumerate(tasks):
            row = max((r for r in members if r["task"] == task), key=lambda r: r["demos"], default=None)
            if row is None:
                continue
            x = j + i * width
            xs.append(x)
            ys.append(100 * row["rate"])
            errors[0].append(100 * (row["rate"] - row["ci95"][0]))
            errors[1].append(100 * (row["ci95"][1] - row["rate"]))
            counts = row.get("per_seed")
            if counts and len(counts) > 1 and None not in counts:  # each training seed's rate on its bar
                per_seed = row["episodes"] / len(counts)
                seed_xs += [x] * len(counts)
                seed_ys += [100 * c / per_seed for c in counts]
            paper = paper_rate(task, method, row["demos"])
            if paper is not None:
                paper_xs.append(x)
                paper_ys.append(paper)
        ax.bar(xs, ys, width, yerr=errors, capsize=3, label=label)
        if seed_xs:
            ax.scatter(seed_xs, seed_ys, s=10, color="black", zorder=3, label=None if seeds_drawn else "each seed")
            seeds_drawn = True
        if paper_xs:
            ax.scatter(
                paper_xs,
                paper_ys,
                marker="_",
                s=width * 900,
                linewidths=2,
                color="dimgray",
                zorder=3,
                label=None if paper_drawn else "paper, real robot (same demos)",
            )
            paper_drawn = True
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(tasks))], [TASK_NAMES.get(t, t) for t in tasks], fontsize=8)
    ax.set(ylabel=_rate_label(rows, split), ylim=(0, 100))
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    with replaced(path) as partial:
        fig.savefig(partial, dpi=100)
    plt.close(fig)


_STOP_RULES = {
    "none": "; LMLS runs to the step limit (no stop distance)",
    "val": "; LMLS stops by a test of d(i_t, i_g) (lmls stop-rule) chosen on each run's own val-start evaluation",
}


_VAL_HELD_OUT = (
    ", and as the reported starts are those val starts, each is scored under the test chosen on the other half "
    "of them (held out)"
)


def _stop_tests(runs: list[dict]) -> list[str]:
    """A table row per run whose stop test was chosen on val (bench --stop-rule val)."""
    from lmls.control.stop_test import StopTest

    rows = []
    for run in sorted((r for r in runs if "stop_rule" in r), key=lambda r: (r["task"], r["method"], r["seed"])):
        stop = run["stop_rule"]
        test = StopTest.of_record(stop).options()
        held_out = stop.get("val_success_end_held_out")  # runs made before it was recorded lack it
        counts = (
            f"{stop['val_success_end_without_stop']} / {stop['val_success_end_with_stop']} / "
            f"{'—' if held_out is None else held_out} of {stop['val_episodes']}"
        )
        cell = f"{METHOD_NAMES.get(run['method'], run['method'])} | {run['task']} | {run['demos']}"
        rows.append(f"| {cell} | {run['representation']} | {run['seed']} | `{test}` | {counts} |")
    return rows


def write_report(out: Path, record: dict) -> Path:
    """Writes tables.md and the PNGs for a results record; returns tables.md."""
    rows = record["aggregates"]
    suite = record["suite"]
    config = record["config"]
    lines = [
        f"# lmls bench {suite}",
        "",
        f"{record['finished_cells']} of the suite's {record.get('suite_cells', record['finished_cells'])} runs "
        f"on {record['machine']['platform']} ({record['machine']['cpus']} CPUs), "
        f"{record['wall_seconds'] / 60:.1f} min wall, peak memory {record['peak_rss_mb']:.0f} MiB. "
        f"Trunk: {config['representation']}, frozen, {config['image_size']} px demos, pool grid {config['pool_grid']}, "
        f"stride {config['stride']}; the paper's push runs on {config.get('push_task', 'push')}, the wrist camera "
        f"pitched {config.get('tilt', 0.0):g} degrees forward"
        + (
            f", demonstrations aimed up to {config['approach_offset']:g} cm beside the object, then corrected"
            if config.get("approach_offset")
            else ""
        )
        + (
            "; every cell's own demonstrations by human-like demonstrators (lmls collect --demonstrators mixed)"
            if config.get("demonstrators") == "mixed"
            else ""
        )
        + (
            f"; the gripper changes state after G has decided it at {config['gripper_patience']} steps in a row"
            if config.get("gripper_patience", 1) != 1
            else ""
        )
        + ("; every run evaluated at its last epoch" if config.get("checkpoint", "best") == "last" else "")
        + f"; each group's training seeds (the seeds column) "
        f"x {config['episodes']} evaluation episodes on the {config.get('split', 'val')} starts with "
        f"{config.get('goal', 'replica')} goal images (the same for every method), max {config['max_steps']} steps"
        f"{_STOP_RULES[config.get('stop_rule', 'none')]}"
        + (_VAL_HELD_OUT if config.get("stop_rule") == "val" and config.get("split", "val") == "val" else "")
        + ". "
        "Cells: success_end, the mean of the seeds' rates (95% interval of a hierarchical bootstrap over seeds and "
        "episodes); 'any' marks success_any where the runs predate success_end; in brackets the paper's "
        "real-robot rate.",
        "",
    ]
    layout = _LAYOUTS.get(suite)
    if layout is not None:
        lines += [*layout(rows, record), ""]
    lines += ["## Every group", "", *_all_groups(rows), ""]
    if record.get("comparisons"):
        lines += [
            "## Paired comparisons",
            "",
            "success_end of LMLS minus each method's, on the same starts and goals; the interval resamples each "
            "method's seeds and, for both at once, the starts. 'better' or 'worse' only where it excludes zero.",
            "",
            *_comparisons(record["comparisons"]),
            "",
        ]
    stops = _stop_tests(record.get("runs", []))
    if stops:
        lines += [
            "## Stop tests chosen on the val starts",
            "",
            "Each run's stop test, chosen by `lmls stop-rule` on its own val-start evaluation without a stop, and "
            "that evaluation's success_end without it, with it (optimistic: chosen there), and held out (each half "
            "of the starts under the test chosen on the other half).",
            "",
            "| method | task | demos | trunk | seed | stop test | val success_end without / with / held out |",
            "|---|---|---|---|---|---|---|",
            *stops,
            "",
        ]
    differing = differing_inputs(record.get("runs", []))
    if differing:
        lines += [
            "## Inputs that differ between runs",
            "",
            "These groups' runs record more than one digest (`dataset_digest`, `trunk_digest`): the folder's "
            "config, collected or pre-trained again (on another machine, or by another version), gave a different "
            "file, so their methods were compared on equal recipes, not on one file.",
            "",
            *(f"- {line}" for line in differing),
            "",
        ]
    for name in _plots(out, rows, config.get("split", "val")):
        lines += [f"![{name}]({name})", ""]
    path = out / "tables.md"
    write_text(path, "\n".join(lines))
    return path
