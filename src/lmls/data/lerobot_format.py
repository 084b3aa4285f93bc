"""The LeRobot v3.0 dataset layout, written and read with pyarrow (no lerobot import).

Layout (LeRobot 0.4.4, `lerobot/datasets/utils.py`):

    meta/info.json                     features (dtype, shape, names), fps, counts, paths
    meta/stats.json                    min/max/mean/std/count/q01..q99 per feature
    meta/tasks.parquet                 task strings (the pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: lengths, file indices,
                                       video time ranges, per-episode stats
    data/chunk-NNN/file-NNN.parquet    one row per frame, one column per non-video feature
    videos/<key>/chunk-NNN/file-NNN.mp4  the episodes of a camera back to back

LeRobot reads rows by position: episode e is row e of the episodes table, frame
`index` i is row i of the concatenated data files, task t is row t of tasks.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from lmls.config_io import read_json
from lmls.errors import DatasetError

__all__ = [
    "CODEBASE_VERSION",
    "DATA_PATH",
    "DEFAULT_FEATURES",
    "EPISODES_PATH",
    "INFO_PATH",
    "STATS_PATH",
    "TASKS_PATH",
    "VIDEO_PATH",
    "arrow_column",
    "column_to_numpy",
    "next_file_index",
    "read_info",
    "read_tasks",
    "write_json",
    "write_tasks",
]

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
CHUNKS_SIZE = 1000
"""Files per chunk folder before the next chunk starts."""

DEFAULT_FEATURES: dict[str, dict] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def next_file_index(chunk_index: int, file_index: int) -> tuple[int, int]:
    """The (chunk, file) after this one: file-999 of a chunk is followed by the next chunk's file-000."""
    if file_index == CHUNKS_SIZE - 1:
        return chunk_index + 1, 0
    return chunk_index, file_index + 1


def write_json(path: Path, payload: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=4, ensure_ascii=False) + "\n")


def read_info(root: Path) -> dict:
    """meta/info.json of the dataset at `root`, checked for the v3 layout."""
    path = Path(root) / INFO_PATH
    if not Path(root).is_dir():
        raise DatasetError(f"{root}: {'not a folder' if Path(root).exists() else 'dataset folder does not exist'}")
    if not path.is_file():
        raise DatasetError(f"{path}: missing; is {root} a LeRobot v3 dataset?")
    info = read_json(path, DatasetError)
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise DatasetError(
            f"{path}: codebase_version is {version!r}; lmls reads LeRobot v3.x datasets "
            "(convert older ones with LeRobot's convert_dataset_v21_to_v30)"
        )
    for key in ("fps", "features", "total_episodes", "total_frames"):
        if key not in info:
            raise DatasetError(f"{path}: the field {key!r} is missing")
    for key in ("fps", "total_episodes", "total_frames"):
        value = info[key]
        if isinstance(value, bool) or not isinstance(value, int | float) or value < 0 or value != int(value):
            raise DatasetError(f"{path}: {key} must be a whole number >= 0, got {value!r}")
    if info["fps"] <= 0:
        raise DatasetError(f"{path}: fps must be > 0, got {info['fps']!r}")
    features = info["features"]
    bad = next((k for k, f in features.items() if not _valid_feature(f)), None) if isinstance(features, dict) else ""
    if bad is not None:
        where = f"features[{bad!r}]" if bad else "features"
        raise DatasetError(f"{path}: {where} must be an object with a dtype string and a shape list of whole numbers")
    templates = {"video_path": ("video_key", "chunk_index", "file_index"), "data_path": ("chunk_index", "file_index")}
    for key, fields in templates.items():
        if key in info:
            _check_path_template(path, key, info[key], fields)
    return info


def _check_path_template(path: Path, key: str, template: object, fields: tuple[str, ...]) -> None:
    """Refuse info.json's `key` unless it is a relative-path template that formats with exactly `fields`."""
    example = {"video_key": "observation.image", "chunk_index": 0, "file_index": 0}
    try:
        formatted = template.format(**{f: example[f] for f in fields}) if isinstance(template, str) else None
    except (KeyError, ValueError, IndexError, AttributeError, TypeError) as err:
        formatted, reason = None, f"{type(err).__name__}: {err}"
    else:
        reason = "not a string" if formatted is None else ""
    if formatted is not None and (Path(formatted).is_absolute() or ".." in Path(formatted).parts):
        formatted, reason = None, "it leaves the dataset folder"
    if formatted is None:
        names = ", ".join("{" + f + "}" for f in fields)
        raise DatasetError(f"{path}: {key} must be a relative path template using {names} ({reason}), got {template!r}")


def _valid_feature(feature: object) -> bool:
    if not isinstance(feature, dict) or not isinstance(feature.get("dtype"), str):
        return False
    shape = feature.get("shape")
    return isinstance(shape, list) and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in shape)


PARQUET_ERRORS = (pa.ArrowException, OSError, UnicodeDecodeError, ValueError, KeyError, IndexError, TypeError)
"""What pyarrow raises reading a damaged parquet file (its footer's strings and counts are read as they are)."""


def read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    """The table in the parquet file at `path` (only `columns` if given); DatasetError naming the file when it is
    missing or not readable parquet."""
    if not Path(path).is_file():
        raise DatasetError(f"{path}: missing")
    try:
        return pq.read_table(path, columns=columns)
    except PARQUET_ERRORS as err:
        raise DatasetError(f"{path}: cannot read ({type(err).__name__}: {err})") from None


# --- Arrow columns ---------------------------------------------------------------------------

_ARROW_TYPES = {
    "float32": pa.float32(),
    "float64": pa.float64(),
    "int64": pa.int64(),
    "int32": pa.int32(),
    "bool": pa.bool_(),
    "uint8": pa.uint8(),
}


def arrow_column(values: np.ndarray, dtype: str, shape: list[int]) -> pa.Array:
    """A per-frame column as LeRobot writes it: scalars for shape [1], fixed-size lists for [n]."""
    if dtype not in _ARROW_TYPES:
        raise DatasetError(f"feature dtype {dtype!r} is not supported; use one of {sorted(_ARROW_TYPES)}")
    values = np.asarray(values, dtype=np.dtype(dtype))
    if list(shape) == [1]:
        return pa.array(values.reshape(-1), type=_ARROW_TYPES[dtype])
    if len(shape) != 1:
        raise DatasetError(f"feature shape {shape} is not supported; flatten it to one dimension")
    flat = pa.array(values.reshape(-1), type=_ARROW_TYPES[dtype])
    return pa.FixedSizeListArray.from_arrays(flat, int(shape[0]))


def column_to_numpy(column: pa.ChunkedArray | pa.Array, shape: list[int] | tuple[int, ...]) -> np.ndarray:
    """A parquet column back to numpy: (N,) for scalar features, (N, n) for vectors."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type):
        width = int(np.prod(shape))
        flat = column.flatten().to_numpy(zero_copy_only=False)
        if flat.size != len(column) * width:
            raise DatasetError(f"a column has rows of the wrong length (expected {width} values per row)")
        return flat.reshape(len(column), width)
    return column.to_numpy(zero_copy_only=False)


# --- meta/tasks.parquet ----------------------------------------------------------------------


def write_tasks(path: Path, tasks: list[str]) -> None:
    """Tasks with the task string as the pandas index, as LeRobot's `load_tasks` expects.

    The pandas metadata is written by hand so that `pd.read_parquet` restores the index
    (LeRobot looks tasks up with `tasks.iloc[task_index].name`).
    """
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def read_tasks(path: Path) -> list[str]:
    """Task strings ordered by task_index, from a tasks.parquet written by lmls or LeRobot."""
    table = read_parquet(path)
    try:
        meta = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        meta = {}  # pandas' index description, only a hint of which column holds the strings
    if not isinstance(meta, dict):
        meta = {}
    index_columns = [c for c in meta.get("index_columns", []) if isinstance(c, str)]
    candidates = [*index_columns, "task", "__index_level_0__"]
    name = next((c for c in candidates if c in table.column_names), None)
    if name is None or "task_index" not in table.column_names:
        raise DatasetError(
            f"{path}: expected a task string index and a task_index column, found columns {table.column_names}"
        )
    order = np.argsort(table.column("task_index").to_numpy())
    strings = table.column(name).to_pylist()
    return [str(strings[i]) for i in order]
