"""Scenario files: built-ins by name, TOML files by path, and reading them safely.

Reading never blocks and never reads without bound: a path must resolve to a regular
file (not a FIFO, a device such as ``/dev/zero``, a socket or a directory) of at most
:data:`MAX_FILE_BYTES`; a UTF-8 byte-order mark is accepted.
"""

from __future__ import annotations

import os
import stat
import tomllib
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from ..checks import describe
from ..errors import FormsimError, ScenarioError
from .model import Scenario, scenario_from_dict
from .schema import set_dotted

__all__ = ["builtin_names", "builtin_text", "load_scenario", "read_source", "MAX_FILE_BYTES"]

#: The largest scenario file read, in bytes (16 MiB: a 1,000-agent scenario with explicit
#: adjacency and distance matrices takes about 10 MB of TOML).
MAX_FILE_BYTES = 16 * 2**20

_KINDS = (
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def builtin_names() -> list[str]:
    """Names of the scenarios shipped with formsim."""
    files = resources.files("formsim.scenario.builtins")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def builtin_text(name: str) -> str:
    """The TOML text of a built-in scenario."""
    if not isinstance(name, str) or name not in builtin_names():
        raise ScenarioError(
            "",
            f"no built-in scenario named {describe(name)}; "
            f"choose one of {builtin_names()} or give a path to a .toml file",
        )
    return resources.files("formsim.scenario.builtins").joinpath(f"{name}.toml").read_text("utf-8")


def load_scenario(
    name_or_path: str | os.PathLike, overrides: Mapping[str, Any] | None = None
) -> Scenario:
    """Load a built-in scenario by name, or a TOML file by path.

    Parameters
    ----------
    name_or_path
        A name from :func:`builtin_names` or the path of a regular TOML file of at most
        :data:`MAX_FILE_BYTES` (any suffix; a bare name is a built-in first).
    overrides
        A mapping of dotted keys to values, applied before validation, e.g.
        ``{"time.rtol": 1e-10, "protocol.a": 1.0, "obstacles[0].radius": 2.0}``.

    Raises
    ------
    ScenarioError
        For a missing, special, oversized or unreadable file, invalid TOML, overrides
        that are not a mapping, an unknown key, or an invalid value; the message names
        the file and the key path.
    """
    if overrides is not None and not isinstance(overrides, Mapping):
        raise ScenarioError(
            "overrides",
            f"must be a mapping of dotted keys to values, e.g. {{'time.rtol': 1e-10}}, "
            f"got {type(overrides).__name__}",
        )
    text, source = read_source(name_or_path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("", f"not valid TOML ({exc}); check the syntax", source) from None
    except RecursionError:
        raise ScenarioError(
            _deepest_key(text),
            "arrays or tables are nested too deeply to parse; scenario data nests "
            "sections, keys and rows of numbers, a few levels at most",
            source,
        ) from None
    if not data:
        raise ScenarioError("", "the file is empty; start from `formsim show paper-b`", source)
    try:
        for key, value in (overrides or {}).items():
            if not isinstance(key, str):
                raise ScenarioError(
                    "overrides", f"key {describe(key)} must be a string such as 'time.rtol'"
                )
            set_dotted(data, key, value)
        return scenario_from_dict(data)
    except FormsimError as exc:
        raise ScenarioError(exc.field, exc.reason, source) from None


def read_source(name_or_path) -> tuple[str, str]:
    """The text of a built-in (by name) or of a scenario file (by path), and its label.

    A string that names a built-in is that built-in; anything else is a path, which must
    resolve (following symbolic links) to a regular file of at most :data:`MAX_FILE_BYTES`.
    The file is opened without blocking and checked again once open, so a FIFO or device
    put in its place in between is refused too.
    """
    if not isinstance(name_or_path, str | os.PathLike):
        raise ScenarioError(
            "",
            f"expected a built-in scenario name or a path, got {type(name_or_path).__name__}",
        )
    s = os.fspath(name_or_path)
    if not isinstance(s, str):
        raise ScenarioError("", "give the path as a string or pathlib.Path, not bytes")
    if isinstance(name_or_path, str) and s in builtin_names():
        return builtin_text(s), f"{s} (built-in)"
    bare = os.sep not in s and "/" not in s and not s.endswith(".toml")
    try:
        st = os.stat(s)
    except FileNotFoundError:
        if bare:
            raise ScenarioError(
                "",
                f"no built-in scenario named {s!r} and no such file; "
                f"choose one of {builtin_names()} or give a path to a .toml file",
            ) from None
        raise ScenarioError(
            "", "no such file; check the path, or run `formsim list` for the built-in names", s
        ) from None
    except (OSError, ValueError) as exc:
        raise ScenarioError("", f"cannot read the path ({_why(exc)}); check it", s) from None
    _check_regular(st, s)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(s, flags)
    except OSError as exc:
        raise ScenarioError("", f"cannot open the file ({_why(exc)})", s) from None
    try:
        _check_regular(os.fstat(fd), s)
        with os.fdopen(fd, "rb", closefd=False) as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ScenarioError("", f"cannot read the file ({_why(exc)})", s) from None
    finally:
        os.close(fd)
    if len(raw) > MAX_FILE_BYTES:
        raise ScenarioError("", _too_big(), s)
    try:
        return raw.decode("utf-8-sig"), Path(s).name
    except UnicodeDecodeError as exc:
        raise ScenarioError(
            "", f"is not UTF-8 text (byte {exc.start}); save the scenario as UTF-8", s
        ) from None


def _check_regular(st: os.stat_result, s: str) -> None:
    if stat.S_ISDIR(st.st_mode):
        raise ScenarioError("", "is a directory; give the path of a .toml scenario file", s)
    if not stat.S_ISREG(st.st_mode):
        kind = next((what for test, what in _KINDS if test(st.st_mode)), "not a regular file")
        raise ScenarioError(
            "", f"is {kind}, not a regular file; give the path of a .toml scenario file", s
        )
    if st.st_size > MAX_FILE_BYTES:
        raise ScenarioError("", _too_big(st.st_size), s)


def _too_big(size: int | None = None) -> str:
    got = f"is {size / 2**20:.1f} MiB, " if size is not None else "is "
    return (
        f"{got}over the {MAX_FILE_BYTES // 2**20} MiB limit of a scenario file; "
        "generate large starts with agents.count and a generator table"
    )


def _why(exc: BaseException) -> str:
    return getattr(exc, "strerror", None) or str(exc) or type(exc).__name__


def _deepest_key(text: str) -> str:
    """The dotted key whose value first nests brackets past a few levels, read off the text.

    Used when ``tomllib`` itself cannot parse the nesting (a RecursionError), so that the
    error still names the key: ``[[obstacles]]`` headers are counted, so the third
    obstacle's ``center`` is ``obstacles[2].center``; a value may span lines. ``""`` if no
    value nests that deep.
    """
    table, key, counts, depth = "", "", {}, 0
    for line in text.splitlines():
        stripped = line.strip()
        if depth == 0:
            if stripped.startswith("[["):
                name = stripped.strip("[] ")
                counts[name] = counts.get(name, -1) + 1
                table = f"{name}[{counts[name]}]"
                continue
            if stripped.startswith("["):
                table = stripped.strip("[] ")
                continue
            name, sep, stripped = stripped.partition("=")
            if not sep:
                continue
            key = name.strip().strip('"')
        in_string = False
        for ch in stripped:
            if ch == '"':
                in_string = not in_string
            elif ch == "#" and not in_string:
                break
            elif not in_string:
                depth += (ch == "[") - (ch == "]")
                if depth > 8:
                    return f"{table}.{key}" if table else key
    return ""
