"""Writing a file so that readers see the old content or the new, never part of it.

:func:`atomic_write` writes to a temporary file with a unique name in the target's
directory, flushes and fsyncs it, renames it over the target with :func:`os.replace`
(atomic on POSIX and Windows within one file system), and then fsyncs the directory,
so that the rename itself survives a power cut. If anything fails on the way (the
writer raises, the disk fills, Ctrl-C), the temporary file is removed and the target
is left as it was.

Temporary names are ``.<name>.<32 hex digits>.tmp`` beside the target; a killed process
can leave one behind, and :func:`temp_files` finds them (a sweep removes them when it
resumes).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

__all__ = ["atomic_write", "temp_files"]

_ATTEMPTS = 100


def _temp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")


def temp_files(directory: str | Path, name: str = "*") -> list[Path]:
    """Temporary files that :func:`atomic_write` left in ``directory`` for targets
    matching the glob ``name`` (a killed process leaves them; they are never complete)."""
    return sorted(Path(directory).glob(f".{name}.*.tmp"))


def _create(path: Path) -> tuple[Path, int]:
    """Create a new temporary file beside ``path``; return its name and descriptor.

    ``O_EXCL`` makes the name unique, as :func:`tempfile.mkstemp` does; unlike
    ``mkstemp``, the file gets the mode ``0o666`` less the umask, the mode
    ``open(path, "wb")`` would give the target (``mkstemp`` gives ``0o600``).
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(_ATTEMPTS):
        tmp = _temp_name(path)
        try:
            return tmp, os.open(tmp, flags, 0o666)
        except FileExistsError:  # pragma: no cover - a 128-bit collision
            continue
    raise FileExistsError(f"no free temporary name beside {path}")  # pragma: no cover


def _fsync_dir(path: Path) -> None:
    """Make a rename in directory ``path`` durable (where the platform allows it)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - Windows cannot open a directory
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some file systems refuse it
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | Path, data: bytes | Callable[[BinaryIO], object]) -> Path:
    """Replace ``path`` with new content, all at once.

    Parameters
    ----------
    path : str or Path
        The target; its directory must exist.
    data : bytes or callable
        The content, or a function that writes it to the binary file object it is
        given (``lambda f: fig.savefig(f, format="png")``, ``pyarrow.parquet.write_table``
        with a table bound, ...). The function must not close the file.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    Exception
        Whatever the writer, the file system or :func:`os.replace` raised; the
        temporary file is gone and ``path`` holds what it held before.
    """
    path = Path(path)
    tmp, fd = _create(path)
    try:
        with os.fdopen(fd, "wb") as f:
            if isinstance(data, bytes | bytearray | memoryview):
                f.write(data)
            else:
                data(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path
