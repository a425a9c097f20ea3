"""Scenario data for studies: a base scenario's TOML data, overrides, and its fingerprint.

A sweep's grid point and a tuning trial are both the base data with a few dotted keys
set; :func:`scenario_data` reads the base once and :func:`build_scenario` applies one
point's (or trial's) values to a copy. :func:`data_sha256` fingerprints the base so
that a resumed sweep or study can check that it runs the same scenario.
"""

from __future__ import annotations

import copy
import hashlib
import json
import tomllib
from collections.abc import Mapping

import numpy as np

from ..errors import FormsimError, ScenarioError

__all__ = ["scenario_data", "build_scenario", "jsonable", "data_sha256"]


def jsonable(obj):
    """``default=`` for :func:`json.dumps`: numpy scalars and arrays as Python data."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def data_sha256(data: dict) -> str:
    """SHA-256 (hex) of ``data`` as canonical JSON (sorted keys, numpy values as Python)."""
    canon = json.dumps(data, sort_keys=True, default=jsonable)
    return hashlib.sha256(canon.encode()).hexdigest()


def build_scenario(data: dict, overrides: Mapping, source: str):
    """The :class:`~formsim.Scenario` of ``data`` with the dotted-key ``overrides`` set
    (``data`` is not changed).

    Raises
    ------
    ScenarioError
        The overrides make an invalid scenario; the message names ``source``.
    """
    from ..scenario import scenario_from_dict, set_dotted

    d = copy.deepcopy(data)
    try:
        for key, value in overrides.items():
            set_dotted(d, key, value)
        return scenario_from_dict(d)
    except FormsimError as exc:
        raise ScenarioError(exc.field, exc.reason, source) from None


def scenario_data(scenario, sets: Mapping | None = None) -> tuple[dict, str]:
    """The TOML data of ``scenario`` (a built-in name, a ``.toml`` path or a
    :class:`~formsim.Scenario`) with the dotted-key ``sets`` applied, and its source name
    for error messages. Shared by sweeps and tuning."""
    from ..scenario import Scenario, read_source, set_dotted

    if isinstance(scenario, Scenario):
        source = f"{scenario.name} (Scenario object)"
        data = scenario.to_dict()
    else:
        text, source = read_source(scenario)
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError("", f"not valid TOML ({exc}); check the syntax", source) from None
    base = copy.deepcopy(data)
    try:
        for k, v in (sets or {}).items():
            set_dotted(base, k, v)
    except FormsimError as exc:
        raise ScenarioError(exc.field, exc.reason, source) from None
    return base, source
