"""The errors lmls raises on bad input.

Each message says what was expected, what was got and, where it helps, what is
available or how to fix it. The CLI prints them as one line and exits non-zero.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable

__all__ = [
    "ConfigError",
    "DatasetError",
    "GeometryError",
    "LmlsError",
    "SourceError",
    "UnknownNameError",
]


class LmlsError(Exception):
    """Base class of every error lmls raises on user input."""


class ConfigError(LmlsError):
    """A config field has a value outside its allowed range."""


class GeometryError(LmlsError, ValueError):
    """A transform, rotation or quaternion is not what it must be (e.g. not rigid, NaN)."""


class DatasetError(LmlsError):
    """A dataset on disk is missing, truncated or inconsistent."""


class SourceError(LmlsError):
    """An input to import or collect from (files, simulator task) is unusable."""


class UnknownNameError(LmlsError, KeyError):
    """A name (task, encoding, command, ...) is not one of the registered names."""

    def __init__(self, kind: str, name: str, available: Iterable[str]) -> None:
        self.kind = kind
        self.name = name
        self.available = list(available)
        close = difflib.get_close_matches(str(name), self.available, n=3, cutoff=0.6)
        hint = f"; did you mean {' or '.join(close)}?" if close else ""
        super().__init__(f"unknown {kind} {name!r}; available: {', '.join(self.available)}{hint}")

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])
