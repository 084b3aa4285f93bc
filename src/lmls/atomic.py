"""Writes that leave either the old state or the complete new one.

A folder (a dataset, a checkpoint, an evaluation) is built in a hidden sibling,
`.<name>.partial-<pid>`, and swapped into place only when complete: on Linux in one
`renameat2(RENAME_EXCHANGE)`, so a process killed at any point leaves the old folder
or the new one at its name, never neither; elsewhere by two renames. An error on the
way removes the sibling and leaves whatever was there before, and a sibling left by a
killed process is removed the next time the folder is built. A file is written to a
sibling and renamed over the old one (`os.replace`, atomic on POSIX file systems).

What is promised is against a process that dies (killed, out of memory, a full disk);
files are not fsync'ed, so a power cut may lose the newest write on file systems that
do not order data before metadata.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = [
    "built_array",
    "link_tree",
    "publish_folder",
    "replaced",
    "staging_folder",
    "write_text",
    "written_whole",
]

_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100


def _exchange_function():
    """libc's renameat2, or None where there is none (not Linux, an old glibc)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        function = libc.renameat2
    except (OSError, AttributeError):
        return None
    function.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    function.restype = ctypes.c_int
    return function


_renameat2 = _exchange_function()


def _exchange(a: Path, b: Path) -> bool:
    """Swaps two existing paths in one step; False where the system cannot (then nothing changed)."""
    if _renameat2 is None:
        return False
    if _renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):  # a file system without the exchange
        return False
    raise OSError(code, os.strerror(code), str(b))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_leftovers(folder: Path) -> None:
    """Removes the staging and old siblings of `folder` that processes no longer alive left behind; an old one
    whose process died between the two renames of a swap without exchange is put back in place first."""
    dead = []
    for sibling in folder.parent.glob(f".{folder.name}.*-*"):
        kind, _, pid = sibling.name[len(folder.name) + 2 :].rpartition("-")
        if kind in ("partial", "old") and pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
            dead.append((kind, sibling))
    for kind, sibling in sorted(dead, key=lambda found: found[0] != "old"):  # the old folders first
        if kind == "old" and not folder.exists():
            os.replace(sibling, folder)
        else:
            shutil.rmtree(sibling, ignore_errors=True)


def staging_folder(folder: Path) -> Path:
    """An empty hidden sibling of `folder` to build it in (this process's own)."""
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    _remove_leftovers(folder)
    staged = folder.parent / f".{folder.name}.partial-{os.getpid()}"
    shutil.rmtree(staged, ignore_errors=True)
    staged.mkdir()
    return staged


def publish_folder(staged: Path, folder: Path) -> None:
    """Moves the complete `staged` folder to `folder`, replacing what was there."""
    folder = Path(folder)
    if not folder.exists():
        os.replace(staged, folder)
        return
    if _exchange(staged, folder):  # `folder` is now the new one, `staged` the old
        shutil.rmtree(staged, ignore_errors=True)
        return
    old = folder.parent / f".{folder.name}.old-{os.getpid()}"
    shutil.rmtree(old, ignore_errors=True)
    os.replace(folder, old)
    os.replace(staged, folder)
    shutil.rmtree(old, ignore_errors=True)


@contextmanager
def written_whole(folder: Path) -> Iterator[Path]:
    """Yields a staging folder for `folder`; publishes it when the block ends, removes it if the block raises."""
    staged = staging_folder(folder)
    try:
        yield staged
        publish_folder(staged, folder)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise


def link_tree(source: Path, target: Path) -> None:
    """Fills the empty folder `target` with `source`'s files as hard links (copies where the file system has
    none), so a new version of a folder can be staged without copying what it leaves unchanged. A file to
    change in `target` must be replaced (written beside and renamed), never written in place: its inode is
    shared with `source`."""
    for path in sorted(Path(source).rglob("*")):
        destination = Path(target) / path.relative_to(source)
        if path.is_dir() and not path.is_symlink():
            destination.mkdir(exist_ok=True)
        elif path.is_symlink():
            os.symlink(os.readlink(path), destination)
        else:
            try:
                os.link(path, destination)
            except OSError:
                shutil.copy2(path, destination)


@contextmanager
def replaced(path: Path) -> Iterator[Path]:
    """Yields a sibling path to write `path`'s new content to; renames it over `path` when the block ends, removes
    it if the block raises, so an interrupted or failed write leaves the old file. The sibling keeps `path`'s
    suffix (a library that picks the format by suffix, as matplotlib's savefig does, writes the same format)."""
    path = Path(path)
    partial = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    try:
        yield partial
        os.replace(partial, path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise


def write_text(path: Path, text: str) -> None:
    """Replaces `path` with `text` in one rename, so an interrupted or failed write leaves the old file."""
    with replaced(path) as partial:
        partial.write_text(text)


@contextmanager
def built_array(path: Path, dtype: object, shape: tuple[int, ...]) -> Iterator[object]:
    """Yields a writable memory-mapped .npy array of `shape` to fill; it becomes `path` when the block ends, and is
    removed if the block raises. The file's blocks are allocated first, so a disk without room for it fails here
    with ENOSPC instead of a SIGBUS when a page of the map is first written."""
    import numpy as np

    path = Path(path)
    partial = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    try:
        array = np.lib.format.open_memmap(partial, mode="w+", dtype=dtype, shape=shape)
        if hasattr(os, "posix_fallocate") and partial.stat().st_size:
            with open(partial, "r+b") as handle:
                os.posix_fallocate(handle.fileno(), 0, partial.stat().st_size)
        yield array
        array.flush()
        del array
        os.replace(partial, path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
