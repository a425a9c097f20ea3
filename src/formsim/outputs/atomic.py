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

:class:`FreshDir` does the same for a whole output folder (``formsim run``, ``compare``,
``reproduce``): the outputs go to a new folder beside the target, which replaces the old
folder only once every file is written, so a folder never holds two runs' files, nor
the files of an old run beside those of a new one (``docs/outputs.md``).
"""

from __future__ import annotations

import fnmatch
import os
import shutil
import uuid
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import BinaryIO

from ..errors import FormsimError

__all__ = ["atomic_write", "temp_files", "FreshDir"]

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


def _strerror(exc: OSError) -> str:
    """``No space left on device``, not ``[Errno 28] No space left on device: '/x/y'``."""
    if exc.strerror:
        return exc.strerror
    return os.strerror(exc.errno) if exc.errno else str(exc)


class FreshDir:
    """An output folder written whole: a fresh folder beside ``target`` that replaces it.

    Creating one checks, before any work is done, that ``target`` can be written: it
    creates the parent folders and an empty temporary folder ``.<name>.<hex>.tmp``
    beside ``target`` (an unwritable place fails here, not after a long simulation).
    Used as a context manager, it yields that temporary folder; on a clean exit
    :meth:`commit` moves the old ``target`` aside, renames the new folder in and
    removes the old one; on any exception (a full disk, Ctrl-C) :meth:`discard`
    removes the new folder and ``target`` is left exactly as it was.

    Parameters
    ----------
    target : str or Path
        The output folder. A symbolic link is followed: its target is replaced.
    owned : iterable of str
        Glob patterns of the names (files or folders) the command writes at the top of
        its folder. An existing ``target`` holding any other name is refused, unless
        ``force``: replacing it would delete files formsim did not write.
    force : bool
        Replace an existing ``target`` whatever it holds.
    option : str
        The option that named ``target``, for error messages (``"--out"``).

    Raises
    ------
    FormsimError
        ``target`` is a file, is the working folder or holds it, holds files formsim
        did not write (without ``force``), or cannot be written; and, from
        :meth:`commit` or the context manager, when writing fails with an
        :class:`OSError` (``target`` is then unchanged).
    """

    def __init__(
        self,
        target: str | Path,
        owned: Iterable[str] = (),
        *,
        force: bool = False,
        option: str = "--out",
    ):
        self.option = option
        self.shown = Path(target)
        target = Path(target)
        if target.is_symlink():
            target = target.resolve()
        self.target = Path(os.path.abspath(target))
        self.owned = tuple(owned)
        self._check(force)
        self.path = self._create()

    # -- checks ------------------------------------------------------------------

    def _error(self, message: str) -> FormsimError:
        return FormsimError(self.option, message)

    def _check(self, force: bool) -> None:
        t = self.target
        if t.exists() and not t.is_dir():
            raise self._error(f"{self.shown} is a file, not a folder; name a folder to write into")
        cwd = Path.cwd().resolve()
        real = t.resolve()
        if real == cwd or real in cwd.parents:
            raise self._error(
                f"{self.shown} is the working folder or holds it, and formsim replaces its "
                "output folder whole; name a new folder, e.g. --out out"
            )
        if t.is_dir() and not force:
            foreign = sorted(p.name for p in t.iterdir() if not self._is_owned(p.name))
            if foreign:
                more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
                raise self._error(
                    f"{self.shown} holds files formsim did not write "
                    f"({', '.join(foreign[:3])}{more}), and formsim replaces its output folder "
                    "whole; name another folder, or pass --force to replace it"
                )

    def _is_owned(self, name: str) -> bool:
        # atomic_write's temporaries (a killed process's) belong to the folder too
        if name.startswith(".") and name.endswith(".tmp"):
            return True
        return any(fnmatch.fnmatchcase(name, pat) for pat in self.owned)

    def _create(self) -> Path:
        parent = self.target.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise self._error(
                f"cannot create {parent}: {_strerror(exc)}; name a folder you can write"
            ) from None
        for _ in range(_ATTEMPTS):
            tmp = parent / f".{self.target.name}.{uuid.uuid4().hex}.tmp"
            try:
                tmp.mkdir()
            except FileExistsError:  # pragma: no cover - a 128-bit collision
                continue
            except OSError as exc:
                raise self._error(
                    f"cannot write in {parent}: {_strerror(exc)}; name a folder you can write"
                ) from None
            return tmp
        raise FileExistsError(f"no free temporary name beside {self.target}")  # pragma: no cover

    # -- the swap ----------------------------------------------------------------

    def commit(self) -> Path:
        """Put the new folder in place of ``target`` (old aside, new in, old removed).

        Returns
        -------
        Path
            ``target``.
        """
        t = self.target
        old = None
        try:
            if t.exists():
                old = t.with_name(f".{t.name}.{uuid.uuid4().hex}.old")
                os.rename(t, old)
            try:
                os.rename(self.path, t)
            except BaseException:
                if old is not None:
                    os.rename(old, t)
                    old = None
                raise
        except OSError as exc:
            self.discard()
            raise self._failed(exc) from exc
        except BaseException:
            self.discard()
            raise
        _fsync_dir(t.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return t

    def discard(self) -> None:
        """Remove the new folder and all it holds; ``target`` is untouched."""
        shutil.rmtree(self.path, ignore_errors=True)

    def _failed(self, exc: OSError) -> FormsimError:
        return self._error(
            f"writing the outputs failed ({_strerror(exc)}); {self.shown} is unchanged and "
            "the new outputs were discarded"
        )

    def __enter__(self) -> Path:
        return self.path

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.commit()
            return False
        self.discard()
        if isinstance(exc, OSError):
            raise self._failed(exc) from exc
        return False
