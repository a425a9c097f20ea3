"""The search space of a tuning study: one :class:`ParamSpec` per searched scenario key.

``--param KEY=log:LO:HI`` (log-uniform floats), ``KEY=LO:HI`` (uniform floats),
``KEY=int:LO:HI`` (integers, inclusive) or ``KEY=V1,V2,...`` (choices).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass

from ...errors import FormsimError

__all__ = ["ParamSpec", "parse_param", "PARAM_HELP"]


@dataclass(frozen=True)
class ParamSpec:
    """One searched scenario key.

    ``kind`` is ``"float"`` (``low``..``high``, uniform or ``log``), ``"int"``
    (``low``..``high`` inclusive) or ``"choice"`` (one of ``choices``).
    """

    key: str
    kind: str
    low: float | int | None = None
    high: float | int | None = None
    log: bool = False
    choices: tuple = ()
    spec: str = ""

    def distribution(self):
        from optuna.distributions import (
            CategoricalDistribution,
            FloatDistribution,
            IntDistribution,
        )

        if self.kind == "float":
            return FloatDistribution(self.low, self.high, log=self.log)
        if self.kind == "int":
            return IntDistribution(self.low, self.high)
        return CategoricalDistribution(list(self.choices))

    def suggest(self, trial):
        if self.kind == "float":
            return trial.suggest_float(self.key, self.low, self.high, log=self.log)
        if self.kind == "int":
            return trial.suggest_int(self.key, self.low, self.high)
        return trial.suggest_categorical(self.key, list(self.choices))

    def text(self) -> str:
        """The spec in ``--param`` syntax."""
        if self.kind == "float":
            return f"{'log:' if self.log else ''}{self.low!r}:{self.high!r}"
        if self.kind == "int":
            return f"int:{self.low}:{self.high}"
        return ",".join(str(c) for c in self.choices)

    def describe(self) -> dict:
        return {
            "key": self.key,
            "kind": self.kind,
            "low": self.low,
            "high": self.high,
            "log": self.log,
            "choices": list(self.choices),
        }


PARAM_HELP = (
    "KEY=log:LO:HI (log-uniform), KEY=LO:HI (uniform), KEY=int:LO:HI (integers, "
    "inclusive) or KEY=V1,V2,... (choices)"
)


def _number(tok: str, label: str, integer: bool = False) -> float | int:
    tok = tok.strip()
    try:
        val = int(tok) if integer else float(tok)
    except ValueError:
        what = "a whole number" if integer else "a number"
        raise FormsimError(label, f"bound {tok!r} is not {what}; write {PARAM_HELP}") from None
    if not math.isfinite(val):
        raise FormsimError(label, f"bound {tok!r} is not finite")
    return val


def _choice(tok: str, label: str):
    tok = tok.strip()
    if not tok:
        raise FormsimError(label, "has an empty choice; write choices as V1,V2,...")
    try:
        val = tomllib.loads(f"v = {tok}")["v"]
    except tomllib.TOMLDecodeError:
        val = tok
    if isinstance(val, float) and not math.isfinite(val):
        raise FormsimError(label, f"choice {tok!r} is not finite")
    if not isinstance(val, bool | int | float | str):
        raise FormsimError(label, f"choice {tok!r} must be a number, true/false or a word")
    return val


def parse_param(text: str | ParamSpec, label: str | None = None) -> ParamSpec:
    """Parse one ``--param KEY=SPEC``.

    ``SPEC`` is ``log:LO:HI`` (log-uniform floats, ``0 < LO < HI``), ``LO:HI`` (uniform
    floats), ``int:LO:HI`` (integers, inclusive) or ``V1,V2,...`` (at least two choices:
    numbers, ``true``/``false`` or words such as kernel names).
    """
    if isinstance(text, ParamSpec):
        return text
    label = label or f"--param {text}"
    key, sep, spec = str(text).partition("=")
    key, spec = key.strip(), spec.strip()
    if not sep or not key:
        raise FormsimError(
            label, f"must look like KEY=SPEC, e.g. protocol.a=log:0.01:30; SPEC is {PARAM_HELP}"
        )
    if not spec:
        raise FormsimError(label, f"has no range; write {PARAM_HELP}")
    if ":" in spec:
        parts = [p.strip() for p in spec.split(":")]
        head = parts[0].lower()
        if head in ("log", "int"):
            parts = parts[1:]
        if len(parts) != 2:
            raise FormsimError(label, f"malformed range {spec!r}; write {PARAM_HELP}")
        integer = head == "int"
        lo, hi = (_number(p, label, integer) for p in parts)
        if not lo < hi:
            raise FormsimError(
                label, f"lower bound ({lo:g}) must be below the upper bound ({hi:g})"
            )
        if head == "log" and lo <= 0:
            raise FormsimError(
                label,
                f"log range bounds ({lo:g}, {hi:g}) must be positive; "
                "use LO:HI for a linear range through zero",
            )
        kind = "int" if integer else "float"
        return ParamSpec(key, kind, lo, hi, log=head == "log", spec=spec)
    if "," not in spec:
        raise FormsimError(
            label,
            f"{spec!r} is a single value, not a search space; fix it "
            "with --set KEY=VALUE, or search with " + PARAM_HELP,
        )
    choices = tuple(_choice(t, label) for t in spec.split(","))
    if len(set(map(repr, choices))) != len(choices):
        raise FormsimError(label, "repeats a choice; list each value once")
    return ParamSpec(key, "choice", choices=choices, spec=spec)


def _values_to_try(p: ParamSpec) -> list:
    if p.kind == "choice":
        return list(p.choices)
    return [p.low, p.high]
