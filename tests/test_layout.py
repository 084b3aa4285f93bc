"""The package layout: data flows one way, so no package imports one that imports it back."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "src" / "lmls"


def package_imports() -> dict[str, set[str]]:
    """Package -> the other lmls packages its modules import (at the top or inside a function)."""
    edges: dict[str, set[str]] = {}
    for file in ROOT.rglob("*.py"):
        parts = file.relative_to(ROOT).parts
        if len(parts) < 2:
            continue  # a top-level module (cli, methods, geometry, ...), not a package
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("lmls."):
                target = node.module.split(".")[1]
                if (ROOT / target).is_dir() and target != parts[0]:
                    edges.setdefault(parts[0], set()).add(target)
    return edges


def cycles(edges: dict[str, set[str]]) -> list[tuple[str, str]]:
    """The imports (a, b) where b, directly or through others, imports a back."""

    def reaches(start: str, goal: str, seen: frozenset[str] = frozenset()) -> bool:
        return any(d == goal or (d not in seen and reaches(d, goal, seen | {d})) for d in edges.get(start, ()))

    return sorted((a, b) for a, targets in edges.items() for b in targets if reaches(b, a))


def test_no_package_imports_one_that_imports_it_back() -> None:
    assert cycles(package_imports()) == []


def test_the_lower_packages_stay_below_the_ones_that_use_them() -> None:
    """models import no other lmls package, data only models (a trunk's features of its frames); the simulated
    tasks only the arm stack; training neither control nor evaluation; control neither training nor evaluation."""
    edges = package_imports()
    assert edges.get("models", set()) == set() and edges.get("data", set()) <= {"models"}
    assert edges.get("arm", set()) == set() and edges.get("envs", set()) <= {"arm"}
    assert not edges.get("training", set()) & {"control", "evaluation", "robot", "sources", "envs"}
    assert not edges.get("control", set()) & {"training", "evaluation"}


def test_the_check_sees_an_import_cycle(tmp_path: Path, monkeypatch) -> None:
    """The cycle test can fail: a module of data importing evaluation (which imports data) is one."""
    import shutil

    copy = tmp_path / "lmls"
    shutil.copytree(ROOT, copy)
    (copy / "data" / "loop_back.py").write_text("from lmls.evaluation.suites import SUITES\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", copy)
    assert ("data", "evaluation") in cycles(package_imports())
