"""glibc's thresholds: big buffers made every step stop costing fresh pages, in spawned workers too."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from lmls import cli, malloc

# Allocates and fills a 40 MB tensor 30 times (about BC's first-layer gradient on the bench's features) and prints
# whether it raised the thresholds and the minor page faults per tensor of the last 10. The heap grows by a few
# hundred MB before glibc reuses the freed tensors, so the first 20 are left out. `keep` raises the thresholds first,
# `spawned` raises them and then measures in a fresh child that does not, `system` leaves glibc's defaults.
_FAULTS = """
import resource, subprocess, sys
import torch
from lmls.malloc import keep_large_buffers
mode = sys.argv[1]
applied = keep_large_buffers() if mode in ("keep", "spawned") else False
if mode == "spawned":
    child = subprocess.run([sys.executable, "-c", sys.argv[2], "system", sys.argv[2]], capture_output=True, text=True)
    print(applied, child.stdout.split()[1])
    raise SystemExit
for i in range(30):
    if i == 20:
        start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    buffer = torch.ones(10_000_000)
    del buffer
print(applied, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start) / 10)
"""


def _faults_per_step(mode: str) -> tuple[bool, float]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != malloc.OPT_OUT}
    out = subprocess.run(
        [sys.executable, "-c", _FAULTS, mode, _FAULTS], env=env, capture_output=True, text=True, check=True
    ).stdout.split()
    return out[0] == "True", float(out[1])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the thresholds are glibc's")
def test_a_big_buffer_made_every_step_reuses_its_pages() -> None:
    applied, kept = _faults_per_step("keep")
    passed_on, inherited = _faults_per_step("spawned")
    untouched, fresh = _faults_per_step("system")
    assert applied and passed_on and not untouched
    assert fresh > 5_000  # 40 MB is about 9,800 pages of 4 KiB, mapped afresh each time by glibc's defaults
    assert kept < 100
    assert inherited < 100  # a worker spawned after the call starts with the same thresholds


def test_the_users_settings_are_left_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(malloc.OPT_OUT, "system")
    assert not malloc.keep_large_buffers()
    monkeypatch.delenv(malloc.OPT_OUT)
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")
    assert not malloc.keep_large_buffers()


def test_a_threshold_outside_a_c_int_names_the_field() -> None:
    with pytest.raises(ValueError, match="trim_threshold=4294967296"):
        malloc.keep_large_buffers(trim_threshold=1 << 32)


def test_the_cli_raises_the_thresholds_before_any_command(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    calls: list[int] = []
    monkeypatch.setattr(cli, "keep_large_buffers", lambda: calls.append(1) or True)
    assert cli.main(["--version"]) == 0
    assert calls == [1]
    assert capsys.readouterr().out.strip()
