"""Scenario files: built-ins by name, TOML files by path, and reading them safely."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from ..errors import FormsimError, ScenarioError
from .model import Scenario, scenario_from_dict
from .schema import set_dotted

__all__ = ["builtin_names", "builtin_text", "load_scenario", "read_source"]


def builtin_names() -> list[str]:
    """Names of the scenarios shipped with formsim."""
    files = resources.files("formsim.scenario.builtins")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def builtin_text(name: str) -> str:
    """The TOML text of a built-in scenario."""
    if name not in builtin_names():
        raise ScenarioError(
            "",
            f"no built-in scenario named {name!r}; "
            f"choose one of {builtin_names()} or give a path to a .toml file",
        )
    return resources.files("formsim.scenario.builtins").joinpath(f"{name}.toml").read_text("utf-8")


def load_scenario(name_or_path: str | Path, overrides: dict[str, Any] | None = None) -> Scenario:
    """Load a built-in scenario by name, or a TOML file by path.

    Parameters
    ----------
    name_or_path
        A name from :func:`builtin_names` or a path to a ``.toml`` file.
    overrides
        Dotted keys to values, applied before validation, e.g.
        ``{"time.rtol": 1e-10, "protocol.a": 1.0, "obstacles[0].radius": 2.0}``.

    Raises
    ------
    ScenarioError
        For a missing or unreadable file, invalid TOML, an unknown key, or an
        invalid value; the message names the file and the key path.
    """
    text, source = read_source(name_or_path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("", f"not valid TOML ({exc}); check the syntax", source) from None
    if not data:
        raise ScenarioError("", "the file is empty; start from `formsim show paper-b`", source)
    try:
        for key, value in (overrides or {}).items():
            set_dotted(data, key, value)
        return scenario_from_dict(data)
    except ScenarioError as exc:
        raise ScenarioError(exc.field, exc.reason, source) from None
    except FormsimError as exc:
        raise ScenarioError(exc.field, exc.reason, source) from None


def read_source(name_or_path) -> tuple[str, str]:
    s = str(name_or_path)
    if isinstance(name_or_path, str) and "/" not in s and not s.endswith(".toml"):
        if s in builtin_names():
            return builtin_text(s), f"{s} (built-in)"
        raise ScenarioError(
            "",
            f"no built-in scenario named {s!r} and no such file; "
            f"choose one of {builtin_names()} or give a path to a .toml file",
        )
    path = Path(s)
    if path.is_dir():
        raise ScenarioError("", "is a directory; give the path of a .toml scenario file", s)
    if not path.exists():
        raise ScenarioError(
            "", "no such file; check the path, or run `formsim list` for the built-in names", s
        )
    try:
        return path.read_text("utf-8"), path.name
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(
            "", f"cannot read the file ({exc.__class__.__name__}); give a UTF-8 TOML file", s
        ) from None
