"""Atomic file writes: write to a temporary name beside the target, then rename.

A crash or an error half-way leaves the old file (or nothing), never a half-written one. The
file is flushed to disk (fsync) before the rename, and the folder after it, so that a power cut
cannot leave an empty file where a good one was.

Permissions: ``mkstemp`` creates its file 0600. Before the rename the file gets the mode any
other tool would give it: the existing target's permission bits when it replaces a file (as
the shell's ``>`` keeps them), else ``0o666 & ~umask``.
"""

from __future__ import annotations

import json
import os
import stat
import tempfile
import threading
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import numpy as np

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process umask, read without changing it where the OS allows (Linux ``/proc``).

    Elsewhere it is read with ``os.umask``, which must set a value to return the old one: the
    interim value is 0o077 (the most private), under a lock, so that a file another thread
    creates in that instant is never more open than intended.
    """
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:
        mask = os.umask(0o077)
        os.umask(mask)
    return mask


def new_file_mode() -> int:
    """Permission bits for a new regular file: ``0o666 & ~umask``."""
    return 0o666 & ~current_umask()


def _mode_for(path: Path) -> int:
    try:
        st = os.stat(path)
    except OSError:
        return new_file_mode()
    return stat.S_IMODE(st.st_mode) if stat.S_ISREG(st.st_mode) else new_file_mode()


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(folder: Path) -> None:
    """Flush a folder's entries (a rename in it) to disk; a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def finish_file(tmp: Path, mode: int) -> None:
    """Give ``tmp`` its final permission bits and flush it to disk (before it is renamed)."""
    os.chmod(tmp, mode)
    _fsync_file(tmp)


def publish_new(tmp: Path, dest: Path) -> bool:
    """Rename ``tmp`` to ``dest`` only if ``dest`` does not exist (never replaces a file).

    Returns False (``tmp`` left in place) when ``dest`` exists. Uses a hard link where the file
    system has them, so that the check and the rename are one atomic step.
    """
    try:
        os.link(tmp, dest)
    except FileExistsError:
        return False
    except OSError:  # no hard links here (FAT, some network file systems): check, then rename
        if os.path.lexists(dest):
            return False
        os.replace(tmp, dest)
    else:
        os.unlink(tmp)
    fsync_dir(dest.parent)
    return True


@contextmanager
def atomic_path(path: str | Path, suffix: str = ""):
    """Yield a temporary path in the target's folder; rename it to ``path`` on success.

    The file gets the target's mode (see the module docstring) and is fsynced before the
    rename. On any exception the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        finish_file(Path(tmp), _mode_for(path))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def numbered_names(path: Path, limit: int = 1000):
    """``path``, then ``STEM.2SUFFIX``, ``STEM.3SUFFIX``, ... (``limit`` names in all)."""
    yield path
    for i in range(2, limit + 1):
        yield path.with_name(f"{path.stem}.{i}{path.suffix}")


def write_new_file(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)``, then give the file the first free name of ``numbered_names(path)``.

    Never replaces an existing file. The file gets ``0o666 & ~umask`` and is fsynced. Returns
    the name used. On any exception nothing is left behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        finish_file(tmp, new_file_mode())
        for dest in numbered_names(path):
            if publish_new(tmp, dest):
                return dest
        raise FileExistsError(f"{path}: it and 999 numbered names beside it exist already")
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` and rename ``tmp`` to ``path`` (see ``atomic_path``)."""
    with atomic_path(path) as tmp:
        write(tmp)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    return atomic_write(path, lambda p: p.write_text(text))


def atomic_write_json(path: str | Path, obj) -> Path:
    """Write ``obj`` as indented, key-sorted JSON to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def atomic_savez(path: str | Path, **arrays) -> Path:
    """``np.savez`` to ``path`` (exactly that name: no ``.npz`` appended) atomically."""

    def write(p: Path) -> None:
        with open(p, "wb") as f:
            np.savez(f, **arrays)

    return atomic_write(path, write)
