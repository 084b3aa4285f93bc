"""Configs as JSON: every command saves the resolved config next to its output.

Configs are dataclasses (tyro turns them into the CLI); this module turns them
into JSON-ready dicts and back, so runs and checkpoints record exactly what
produced them.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import enum
import json
import sys
import typing
from pathlib import Path
from typing import Any, TypeVar

from lmls import __version__
from lmls.atomic import write_text
from lmls.errors import LmlsError

__all__ = [
    "config_record",
    "config_to_dict",
    "differing_settings",
    "flat_config",
    "flatten",
    "read_json",
    "save_config",
]

T = TypeVar("T")


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def config_to_dict(config: object) -> dict[str, Any]:
    """A config dataclass as a JSON-ready dict (enums by value, paths as strings)."""
    if not dataclasses.is_dataclass(config):
        raise TypeError(f"expected a dataclass, got {type(config).__name__}")
    return _plain(config)


def config_record(command: str, config: object) -> dict[str, Any]:
    """What a command saves: its name, lmls version, time, argv and resolved config."""
    return {
        "command": command,
        "lmls_version": __version__,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "argv": sys.argv[1:],
        "config_type": type(config).__name__,
        "config": config_to_dict(config),
    }


def save_config(path: Path, command: str, config: object) -> Path:
    """Writes `config_record(command, config)` to `path` as indented JSON."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text(path, json.dumps(config_record(command, config), indent=2) + "\n")
    return path


def _names(cls: type) -> set[str]:
    """Every field name of a config dataclass and of the configs nested in it."""
    hints = typing.get_type_hints(cls)
    names = set()
    for f in dataclasses.fields(cls):
        names.add(f.name)
        if dataclasses.is_dataclass(hints[f.name]):
            names |= _names(hints[f.name])
    return names


def _build(cls: type, values: dict[str, Any], default: Any = None) -> Any:
    hints = typing.get_type_hints(cls)
    chosen: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if f.name in values:
            chosen[f.name] = values.pop(f.name)
        elif dataclasses.is_dataclass(kind) and (required or _names(kind) & set(values)):
            inner = getattr(default, f.name) if default is not None else None
            if inner is None and not required:
                inner = f.default_factory()
            chosen[f.name] = _build(kind, values, inner)
    return cls(**chosen) if default is None else dataclasses.replace(default, **chosen)


def flat_config(cls: type[T], **values: Any) -> T:
    """A config of type `cls` from flat field names, as the CLI's flags name them: `flat_config(LMLSConfig,
    dataset=path, epochs=40, negatives=256)` sets run.dataset, optim.epochs and sampler.negatives. A nested
    config's fields keep their defaults (its owner's, e.g. BC's 200 epochs) unless named."""
    known = _names(cls)
    unknown = sorted(set(values) - known)
    if unknown:
        raise TypeError(f"{cls.__name__} has no field {', '.join(unknown)}; fields: {', '.join(sorted(known))}")
    return _build(cls, dict(values))


def flatten(value: dict, prefix: str = "") -> dict[str, Any]:
    """A nested dict (a config as JSON) with dotted keys: {"run": {"seed": 0}} -> {"run.seed": 0}."""
    out: dict[str, Any] = {}
    for key, item in value.items():
        out |= flatten(item, f"{prefix}{key}.") if isinstance(item, dict) else {f"{prefix}{key}": item}
    return out


def differing_settings(
    saved: dict, current: dict, defaults: dict, skip: tuple[str, ...] = ()
) -> list[tuple[str, Any, Any]]:
    """(dotted name, saved value, current value) of each setting of `current` that `saved` (both configs as
    dicts) holds otherwise. A setting `saved` lacks (an option added to lmls since) counts as its default, which
    is what the saved run was made with. Names in `skip`, and the fields under them, are not compared."""
    saved, default = flatten(saved), flatten(defaults)
    skipped = lambda key: any(key == s or key.startswith(f"{s}.") for s in skip)  # noqa: E731
    return [
        (key, saved.get(key, default.get(key)), value)
        for key, value in flatten(current).items()
        if not skipped(key) and saved.get(key, default.get(key)) != value
    ]


def read_json(path: Path, error: type[LmlsError] = LmlsError, expect: type = dict, fix: str = "") -> Any:
    """The JSON value of the file at `path`, which must be a JSON `expect` (dict or list); otherwise `error`
    naming the file and what is wrong, with `fix` (how to repair it) appended."""
    hint = f"; {fix}" if fix else ""
    try:
        value = json.loads(Path(path).read_bytes())
    except FileNotFoundError:
        raise error(f"{path}: no such file{hint}") from None
    except IsADirectoryError:
        raise error(f"{path}: a folder, not a JSON file{hint}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise error(f"{path}: not valid JSON ({err}){hint}") from None
    if not isinstance(value, expect):
        name = {dict: "object", list: "list"}.get(expect, expect.__name__)
        raise error(f"{path}: expected a JSON {name}, got a JSON {type(value).__name__}{hint}")
    return value
