"""Gripper labels of a dataset: read them, edit them by frame ranges, write them back in place.

    lmls label runs/push --closed 0:40:95 1:30      # episode 0: 40..94 closed, episode 1: 30.. closed
    lmls label runs/push --episode 3 --closed 40:95 --unlabel 38:40
    lmls label runs/official --from-csv demos/     # the authors' per-demonstration CSVs
    lmls label runs/push                            # a labelling web page on 127.0.0.1 (label_server.py)

Labels live in the `gripper_label` column of the data files (1 closed, 0 open,
-1 unlabelled); G trains on the labelled frames. `write_labels` rewrites that
column of the files it touches, recomputes the column's per-episode and aggregated
statistics as the writer computes them, and appends who labelled what to
meta/lmls_labels.json, all in a staged copy of the dataset (hard links to the files
it leaves alone) that replaces the dataset in one swap (`lmls.atomic`). Every
input is checked before the first file is written. Frame indices are stored
frames (no stride), STOP exclusive.
"""

from __future__ import annotations

import datetime as _dt
import getpass
import itertools
import logging
import os
import shutil
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import tyro

from lmls import __version__
from lmls.atomic import link_tree, publish_folder, staging_folder
from lmls.config_io import read_json
from lmls.data import lerobot_format as fmt
from lmls.data import schema
from lmls.data.episode import GRIPPER_CLOSED, GRIPPER_OPEN, GRIPPER_UNLABELLED
from lmls.data.lerobot_reader import LeRobotReader
from lmls.data.stats import aggregate_stats, compute_stats
from lmls.errors import ConfigError, DatasetError, SourceError

__all__ = [
    "LABELS_RECORD",
    "EpisodeLabels",
    "LabelConfig",
    "LabelRange",
    "apply_ranges",
    "closed_runs",
    "csv_ranges",
    "episode_length",
    "format_summary",
    "label_dataset",
    "open_lmls_dataset",
    "parse_range",
    "read_labels",
    "summarize_labels",
    "write_labels",
]

log = logging.getLogger(__name__)

LABELS_RECORD = "lmls_labels.json"
"""meta/<this>: who labelled which episode when, and how many frames (a record; nothing reads labels from it)."""
_RECORD_VERSION = 1
_VALUES = (GRIPPER_UNLABELLED, GRIPPER_OPEN, GRIPPER_CLOSED)


@dataclass
class LabelConfig:
    """Mark where the gripper is closed or open; written into the dataset's gripper_label column.

    With no --closed/--open/--unlabel/--from-csv/--show it serves a labelling web page on 127.0.0.1.
    Frame indices are stored frames, STOP exclusive.
    """

    dataset: Annotated[Path, tyro.conf.Positional]
    """Dataset folder (an lmls dataset, LeRobot v3 layout)."""
    closed: tuple[str, ...] = ()
    """Whole episodes from where the gripper closes: EP:CLOSE[:OPEN] marks CLOSE..OPEN-1 closed (OPEN: the end
    by default) and the episode's other frames open; EP alone: all closed. With --episode: CLOSE[:OPEN]."""
    open: tuple[str, ...] = ()
    """Frames to mark open, the rest of the episode unchanged: EP[:START[:STOP]] (EP alone: the whole episode).
    With --episode: START[:STOP]."""
    unlabel: tuple[str, ...] = ()
    """Frames to mark unlabelled (-1: G does not train on them), in the form of --open."""
    episode: int | None = None
    """Episode the other options refer to, so their values leave out EP: (the web page starts at it)."""
    from_csv: tuple[str, ...] = ()
    """The authors' gripper CSVs ([EP:]PATH): a CSV, a demonstration folder holding one, or a folder of them.
    Without EP or --episode, a demonstration folder labels the episode of its name (as lmls import official names
    episodes)."""
    show: bool = False
    """Print each episode's labelled and closed frame counts and closed ranges (after any edits)."""
    port: int = 8765
    """Port of the web page, bound to 127.0.0.1 only (0: any free port)."""
    display_px: int = 512
    """Longest side of a frame on the web page, pixels (small frames are scaled up, nearest neighbour)."""
    user: str | None = None
    """Name recorded in meta/lmls_labels.json (default: the login name)."""

    def __post_init__(self) -> None:
        if self.episode is not None and self.episode < 0:
            raise ConfigError(f"episode must be >= 0, got {self.episode}")
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"port must be in [0, 65535], got {self.port}")
        if self.display_px < 16:
            raise ConfigError(f"display_px must be >= 16, got {self.display_px}")
        self.ranges()  # raises on syntax errors
        for spec in self.from_csv:
            _split_csv_spec(spec, self.episode)

    @property
    def interactive(self) -> bool:
        """Serve the web page: nothing to apply and nothing to show."""
        return not (self.closed or self.open or self.unlabel or self.from_csv or self.show)

    def ranges(self) -> list[LabelRange]:
        """The --closed, --open and --unlabel ranges (episodes and frames not yet checked against a dataset)."""
        flags = (("closed", self.closed, GRIPPER_CLOSED), ("open", self.open, GRIPPER_OPEN))
        flags += (("unlabel", self.unlabel, GRIPPER_UNLABELLED),)
        return [parse_range(text, value, f"--{flag}", self.episode) for flag, texts, value in flags for text in texts]

    @property
    def relabelled(self) -> set[int]:
        """Episodes given by --closed, whose other frames become open."""
        return {r.episode for r in self.ranges() if r.value == GRIPPER_CLOSED}


# --- ranges ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LabelRange:
    """Frames start..stop-1 of an episode get `value`."""

    episode: int
    start: int
    stop: int | None
    """Exclusive; None: the episode's end."""
    value: int
    """1 closed, 0 open, -1 unlabelled."""
    origin: str
    """What it came from, for messages: "--closed 3:40:95"."""


def parse_range(text: str, value: int, flag: str, episode: int | None = None) -> LabelRange:
    """EP[:START[:STOP]], or START[:STOP] when `episode` is given, as a LabelRange."""
    form, example = ("START[:STOP]", "40:95") if episode is not None else ("EP[:START[:STOP]]", "3:40:95")
    parts = text.split(":")
    if not all(p.isdigit() for p in parts) or len(parts) > (2 if episode is not None else 3):
        raise ConfigError(f"{flag} {text!r}: expected {form} with non-negative integers, e.g. {example}")
    numbers = [int(p) for p in parts]
    if episode is None:
        episode, numbers = numbers[0], numbers[1:]
    start = numbers[0] if numbers else 0
    stop = numbers[1] if len(numbers) > 1 else None
    if stop is not None and stop <= start:
        raise ConfigError(f"{flag} {text!r}: STOP {stop} must be greater than START {start}")
    return LabelRange(episode, start, stop, value, f"{flag} {text}")


def apply_ranges(
    root: Path, current: Sequence[np.ndarray], ranges: Iterable[LabelRange], relabelled: Iterable[int] = ()
) -> dict[int, np.ndarray]:
    """New labels of every episode the ranges touch; frames of `relabelled` episodes that no range covers
    become open, other frames keep their `current` label. Raises DatasetError on a range outside its episode
    or two ranges that share a frame."""
    relabelled = set(relabelled)
    by_episode: dict[int, list[tuple[int, int, LabelRange]]] = {}
    for r in ranges:
        length = episode_length(root, current, r.episode, r.origin)
        stop = length if r.stop is None else r.stop
        if r.start >= length or stop > length:
            raise DatasetError(
                f"{root}: {r.origin}: frames {r.start}:{stop} are outside episode {r.episode}, "
                f"which has frames 0..{length - 1} (START below {length}, STOP at most {length})"
            )
        by_episode.setdefault(r.episode, []).append((r.start, stop, r))
    for episode in relabelled:
        episode_length(root, current, episode, f"episode {episode}")
        by_episode.setdefault(episode, [])
    out = {}
    for episode, spans in by_episode.items():
        spans.sort(key=lambda s: s[:2])
        for (_, stop_a, a), (start_b, _, b) in itertools.pairwise(spans):
            if start_b < stop_a:
                raise DatasetError(
                    f"{root}: {a.origin} and {b.origin} both label frames {start_b}:{stop_a} of episode "
                    f"{episode}; give each frame one label"
                )
        labels = np.zeros_like(current[episode]) if episode in relabelled else current[episode].copy()
        for start, stop, r in spans:
            labels[start:stop] = r.value
        out[episode] = labels
    return out


def episode_length(root: Path, current: Sequence[np.ndarray], episode: int, origin: str) -> int:
    """The length of `episode` in `current` (labels per episode); DatasetError naming `origin` if it is missing."""
    if not 0 <= episode < len(current):
        raise DatasetError(f"{root}: {origin}: episode {episode} does not exist (episodes 0..{len(current) - 1})")
    return len(current[episode])


def closed_runs(labels: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) runs of closed frames."""
    closed = np.r_[0, (np.asarray(labels) == GRIPPER_CLOSED).astype(np.int8), 0]
    edges = np.flatnonzero(np.diff(closed))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


# --- the authors' CSVs -----------------------------------------------------------------------------


def _split_csv_spec(spec: str, episode: int | None) -> tuple[int | None, Path]:
    head, sep, tail = spec.partition(":")
    if sep and head.isdigit():
        if episode is not None:
            raise ConfigError(f"--from-csv {spec!r}: leave out EP: when --episode is given")
        return int(head), Path(tail)
    return episode, Path(spec)


def csv_ranges(root: Path, spec: str, episode: int | None, reader: LeRobotReader) -> list[tuple[int, list[LabelRange]]]:
    """(episode, closed ranges) of each demonstration a --from-csv value names (the episode's other frames are
    open), read with `read_gripper_csv`."""
    from lmls.data.recordings import natural_key, read_gripper_csv

    episode, path = _split_csv_spec(spec, episode)
    if path.is_file():
        folders = [path.parent]
        first = min(path.parent.glob("*.csv"), default=None)
        if first != path:
            raise DatasetError(
                f"{path}: the authors' format reads the first CSV of a demonstration folder, here "
                f"{first.name if first else 'none'}; give that one or move {path.name} into a folder of its own"
            )
    elif path.is_dir() and any(path.glob("*.csv")):
        folders = [path]
    elif path.is_dir():
        folders = sorted((d for d in path.iterdir() if d.is_dir() and any(d.glob("*.csv"))), key=natural_key)
    else:
        folders = []
    if not folders:
        raise DatasetError(f"{path}: no gripper CSV here (a CSV, a folder holding one, or a folder of such folders)")
    if episode is not None and len(folders) > 1:
        raise DatasetError(f"{path}: holds {len(folders)} demonstrations; give one (EP:FOLDER) or leave out EP")
    names = [str(reader.episode_info(e).get("name", "")) for e in range(reader.num_episodes)]
    out = []
    for folder in folders:
        target = episode if episode is not None else _episode_named(root, names, folder)
        if not 0 <= target < reader.num_episodes:
            raise DatasetError(f"{root}: --from-csv {spec}: episode {target} does not exist (0..{len(names) - 1})")
        try:
            labels = read_gripper_csv(folder, int(reader.lengths[target]))
        except SourceError as err:
            raise DatasetError(f"{err} (episode {target} of {root}); fix the CSV or its episode") from None
        origin = f"--from-csv {folder}"
        out.append((target, [LabelRange(target, a, b, GRIPPER_CLOSED, origin) for a, b in closed_runs(labels)]))
    return out


def _episode_named(root: Path, names: list[str], folder: Path) -> int:
    matches = [e for e, name in enumerate(names) if name == folder.name]
    if len(matches) != 1:
        found = "no episode" if not matches else f"episodes {matches}"
        raise DatasetError(
            f"{root}: {found} named {folder.name!r} (the demonstration folder {folder}); "
            f"name its episode as EP:{folder} or with --episode"
        )
    return matches[0]


# --- reading and writing ---------------------------------------------------------------------------


def open_lmls_dataset(root: Path) -> LeRobotReader:
    """The layout reader of `root`, refused unless it is an lmls dataset with a gripper_label column."""
    reader = LeRobotReader(Path(root))
    missing = [k for k in (schema.POSE_KEY, schema.GRIPPER_KEY) if k not in reader.features]
    if missing:
        raise DatasetError(
            f"{reader.root / fmt.INFO_PATH}: not an lmls dataset (no {', '.join(missing)} feature); "
            "import it with `lmls import lerobot` first"
        )
    return reader


def read_labels(root: Path) -> list[np.ndarray]:
    """(T,) int64 gripper labels of every episode, stored frames."""
    return _episode_labels(open_lmls_dataset(root))


def _episode_labels(reader: LeRobotReader) -> list[np.ndarray]:
    labels = reader.column(schema.GRIPPER_KEY).astype(np.int64).reshape(-1)
    return [labels[reader.episode_slice(e)].copy() for e in range(reader.num_episodes)]


def write_labels(
    root: Path, new: dict[int, np.ndarray], method: str, user: str | None = None, details: dict | None = None
) -> Path:
    """Stores the labels of the episodes in `new` (others unchanged) in `root`; returns the record's path."""
    reader = open_lmls_dataset(root)
    root = reader.root
    labels = reader.column(schema.GRIPPER_KEY).astype(np.int64).reshape(-1).copy()
    for episode, values in sorted(new.items()):
        rows = _checked_rows(reader, episode, values)
        labels[rows] = values
    record_path, stats_path = root / "meta" / LABELS_RECORD, root / fmt.STATS_PATH
    record = _updated_record(reader, labels, sorted(new), method, user, details)
    stats = _read_json(stats_path) if stats_path.is_file() else None
    per_episode = [
        compute_stats(labels[reader.episode_slice(e)].astype(np.float64)) for e in range(reader.num_episodes)
    ]
    # The new version is staged as a sibling holding hard links to every unchanged file, then swapped in whole:
    # a process killed at any point leaves the old dataset or the new one, never a mix of their files.
    staged = staging_folder(root)
    pending: list[tuple[Path, Path]] = []  # (temporary, final) in the staged copy
    try:
        link_tree(root, staged)

        def place(path: Path) -> Path:
            final = staged / path.relative_to(root)
            pending.append((final.with_name(f".{final.name}.new"), final))
            return pending[-1][0]

        _rewrite_data_files(reader, labels, place)
        _rewrite_episode_stats(reader, per_episode, set(new), place)
        if stats is not None:
            stats[schema.GRIPPER_KEY] = {k: v.tolist() for k, v in aggregate_stats(per_episode).items()}
            fmt.write_json(place(stats_path), stats)
        fmt.write_json(place(record_path), record)
        for temp, final in pending:  # a link is replaced, so the old dataset's file is left as it was
            os.replace(temp, final)
        reader.close()
        publish_folder(staged, root)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise
    return record_path


def _checked_rows(reader: LeRobotReader, episode: int, values: np.ndarray) -> slice:
    if not 0 <= episode < reader.num_episodes:
        raise DatasetError(f"{reader.root}: episode {episode} does not exist (episodes 0..{reader.num_episodes - 1})")
    rows = reader.episode_slice(episode)
    values = np.asarray(values)
    if values.shape != (rows.stop - rows.start,):
        raise DatasetError(
            f"{reader.root}: episode {episode} has {rows.stop - rows.start} frames, got {values.size} labels"
        )
    if not np.isin(values, _VALUES).all():
        raise DatasetError(f"{reader.root}: labels of episode {episode} must be -1, 0 or 1, got {np.unique(values)}")
    return rows


def _read_json(path: Path) -> dict:
    return read_json(path, DatasetError, fix="restore it or delete it")


def _compression(meta: pq.FileMetaData) -> str:
    return meta.row_group(0).column(0).compression.lower() if meta.num_row_groups else "snappy"


def _rewrite_data_files(reader: LeRobotReader, labels: np.ndarray, place: Callable[[Path], Path]) -> None:
    """New versions (at `place(path)`) of the data files whose gripper_label column differs from `labels`, row
    groups kept."""
    offset = 0
    old = reader.column(schema.GRIPPER_KEY).reshape(-1)
    for path in sorted((reader.root / "data").glob("*/*.parquet")):
        source = pq.ParquetFile(path)
        rows = slice(offset, offset + source.metadata.num_rows)
        offset = rows.stop
        if np.array_equal(old[rows], labels[rows]):
            continue
        column = source.schema_arrow.get_field_index(schema.GRIPPER_KEY)
        field = source.schema_arrow.field(column)
        with pq.ParquetWriter(place(path), source.schema_arrow, compression=_compression(source.metadata)) as writer:
            start = rows.start
            for group in range(source.num_row_groups):
                table = source.read_row_group(group)
                values = pa.array(labels[start : start + table.num_rows], type=field.type)
                writer.write_table(table.set_column(column, field, values))
                start += table.num_rows


def _rewrite_episode_stats(
    reader: LeRobotReader,
    per_episode: list[dict[str, np.ndarray]],
    episodes: set[int],
    place: Callable[[Path], Path],
) -> None:
    """New versions (at `place(path)`) of the episode metadata files that hold `episodes`, with their
    gripper_label stats."""
    prefix = f"stats/{schema.GRIPPER_KEY}/"
    for path in sorted((reader.root / "meta" / "episodes").glob("*/*.parquet")):
        table = pq.read_table(path)
        indices = table.column("episode_index").to_pylist()
        names = [n for n in table.column_names if n.startswith(prefix)]
        if not names or not episodes & set(indices):
            continue
        for name in names:
            stat = name[len(prefix) :]
            values = [per_episode[e][stat].tolist() if stat in per_episode[e] else None for e in indices]
            field = table.schema.field(name)
            table = table.set_column(table.column_names.index(name), field, pa.array(values, type=field.type))
        pq.write_table(table, place(path), compression=_compression(pq.ParquetFile(path).metadata))


def _updated_record(
    reader: LeRobotReader,
    labels: np.ndarray,
    episodes: list[int],
    method: str,
    user: str | None,
    details: dict | None,
) -> dict:
    """meta/lmls_labels.json with this labelling appended."""
    path = reader.root / "meta" / LABELS_RECORD
    record = _read_json(path) if path.is_file() else {"format_version": _RECORD_VERSION, "episodes": {}, "history": []}
    if not isinstance(record.get("episodes"), dict) or not isinstance(record.get("history"), list):
        raise DatasetError(f"{path}: expected 'episodes' (object) and 'history' (list); restore it or delete it")
    who = user or _login_name()
    when = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    summaries = summarize_labels([labels[reader.episode_slice(e)] for e in episodes], episodes)
    for summary in summaries:
        record["episodes"][str(summary.episode)] = {**summary.as_dict(), "user": who, "time": when, "method": method}
    record["history"].append(
        {
            "time": when,
            "user": who,
            "method": method,
            "lmls_version": __version__,
            "labelled_frames": {str(s.episode): s.labelled for s in summaries},
            "closed_frames": {str(s.episode): s.closed for s in summaries},
            **({"details": details} if details else {}),
        }
    )
    return record


def _login_name() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"


# --- summaries -------------------------------------------------------------------------------------


@dataclass
class EpisodeLabels:
    """How much of an episode is labelled."""

    episode: int
    length: int
    labelled: int
    closed: int
    closed_ranges: list[tuple[int, int]]
    """[start, stop) runs of closed frames."""

    def as_dict(self) -> dict[str, object]:
        return {**self.__dict__, "closed_ranges": [list(r) for r in self.closed_ranges]}


def summarize_labels(labels: Sequence[np.ndarray], episodes: Sequence[int] | None = None) -> list[EpisodeLabels]:
    """One EpisodeLabels per array; `episodes` are their indices (default 0, 1, ...)."""
    indices = range(len(labels)) if episodes is None else episodes
    return [
        EpisodeLabels(int(e), len(v), int((v >= 0).sum()), int((v == GRIPPER_CLOSED).sum()), closed_runs(v))
        for e, v in zip(indices, labels, strict=True)
    ]


def format_summary(summaries: Sequence[EpisodeLabels]) -> str:
    """A table: episode, frames, labelled, closed, closed ranges; and a total line."""
    lines = [f"{'episode':>7}  {'frames':>6}  {'labelled':>8}  {'closed':>6}  closed ranges (start:stop)"]
    for s in summaries:
        ranges = " ".join(f"{a}:{b}" for a, b in s.closed_ranges) or "-"
        lines.append(f"{s.episode:>7}  {s.length:>6}  {s.labelled:>8}  {s.closed:>6}  {ranges}")
    labelled = sum(s.labelled for s in summaries)
    done = sum(s.labelled == s.length for s in summaries)
    lines.append(
        f"{labelled}/{sum(s.length for s in summaries)} frames labelled; {done}/{len(summaries)} episodes fully"
    )
    return "\n".join(lines)


# --- the command -----------------------------------------------------------------------------------


def label_dataset(config: LabelConfig) -> tuple[list[int], list[EpisodeLabels]]:
    """Applies the config's ranges and CSVs (all checked first); returns the changed episodes and the
    summaries to show (--episode's only, if given)."""
    from lmls.config_io import config_to_dict

    reader = open_lmls_dataset(config.dataset)
    root = reader.root
    current = _episode_labels(reader)
    ranges, relabelled = config.ranges(), config.relabelled
    for spec in config.from_csv:
        for episode, closed in csv_ranges(root, spec, config.episode, reader):
            ranges += closed
            relabelled.add(episode)
    if config.episode is not None:
        episode_length(root, current, config.episode, "--episode")
    new = apply_ranges(root, current, ranges, relabelled)
    if new:
        write_labels(root, new, "cli", config.user, {"config": config_to_dict(config)})
        current = read_labels(root)
    shown = [config.episode] if config.episode is not None else list(range(len(current)))
    return sorted(new), summarize_labels([current[e] for e in shown], shown)
