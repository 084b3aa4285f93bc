"""Writes that leave either the old state or the complete new one.

A folder (a dataset, a checkpoint, an evaluation) is built in a hidden sibling,
`.<name>.partial-<pid>`, and swapped into place only when complete; an error on the way
removes the sibling and leaves whatever was there before. A file is written to a sibling
and renamed over the old one (`os.replace`, atomic on POSIX file systems).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["publish_folder", "staging_folder", "write_text", "written_whole"]


def staging_folder(folder: Path) -> Path:
    """An empty hidden sibling of `folder` to build it in (this process's own)."""
    folder = Path(folder)
    staged = folder.parent / f".{folder.name}.partial-{os.getpid()}"
    shutil.rmtree(staged, ignore_errors=True)
    staged.mkdir(parents=True)
    return staged


def publish_folder(staged: Path, folder: Path) -> None:
    """Moves the complete `staged` folder to `folder`, replacing what was there (moved aside, then removed)."""
    folder = Path(folder)
    if folder.exists():
        old = folder.parent / f".{folder.name}.old-{os.getpid()}"
        shutil.rmtree(old, ignore_errors=True)
        os.replace(folder, old)
        os.replace(staged, folder)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(staged, folder)


@contextmanager
def written_whole(folder: Path) -> Iterator[Path]:
    """Yields a staging folder for `folder`; publishes it when the block ends, removes it if the block raises."""
    staged = staging_folder(folder)
    try:
        yield staged
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise
    publish_folder(staged, folder)


def write_text(path: Path, text: str) -> None:
    """Replaces `path` with `text` in one rename, so an interrupted write leaves the old file."""
    path = Path(path)
    partial = path.with_name(f".{path.name}.partial-{os.getpid()}")
    partial.write_text(text)
    os.replace(partial, path)
