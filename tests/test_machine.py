"""`lmls.machine.describe`, what results JSON records of the machine, reads /proc/cpuinfo's model and flags."""

from __future__ import annotations

from pathlib import Path

import torch

from lmls.machine import FLAGS, cpuinfo, describe


def test_the_model_and_the_first_cores_flags_are_read(tmp_path: Path) -> None:
    text = (
        "processor\t: 0\nmodel name\t: Some CPU 9000\nflags\t\t: fpu sse2 avx2 fma avx512f\n\n"
        "processor\t: 1\nmodel name\t: Some CPU 9000\nflags\t\t: fpu\n"
    )
    (tmp_path / "cpuinfo").write_text(text)
    assert cpuinfo(tmp_path / "cpuinfo") == ("Some CPU 9000", {"fpu", "sse2", "avx2", "fma", "avx512f"})


def test_without_cpuinfo_the_platforms_name_stands_in(tmp_path: Path) -> None:
    model, flags = cpuinfo(tmp_path / "missing")
    assert model and flags == set()


def test_describe_names_the_kernels_flags_and_threads() -> None:
    record = describe()
    assert set(record["flags"]) <= set(FLAGS)
    assert record["threads"] == torch.get_num_threads() and record["torch"] == torch.__version__
    assert record["cpu"] == cpuinfo()[0]
