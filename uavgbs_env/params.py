"""Mission parameters (PROBLEM.md, "Parameters") and the contest presets."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, fields, replace

from .errors import UAVGBSError


class ParameterError(UAVGBSError, ValueError):
    """A parameter is missing, unknown or out of range."""


@dataclass(frozen=True)
class Params:
    """Error limits and failure model of one mission.

    ``alpha1, alpha2``: arrival limits (v, h) at a vertical-correction (V) station;
    ``beta1, beta2``: arrival limits (v, h) at a horizontal-correction (H) station;
    ``theta``: arrival limit of both errors at B; ``delta``: error growth per metre;
    ``p``: success probability of a correction at a problem station;
    ``cap``: the corrected error after a failed correction is ``min(e, cap)``.
    """

    alpha1: float
    alpha2: float
    beta1: float
    beta2: float
    theta: float
    delta: float
    p: float = 0.8
    cap: float = 5.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParameterError(f"parameter {f.name}={value!r} is not a number")
            if not math.isfinite(value):
                raise ParameterError(f"parameter {f.name}={value!r} is not finite")
            object.__setattr__(self, f.name, float(value))
        for name in ("alpha1", "alpha2", "beta1", "beta2", "theta"):
            if getattr(self, name) <= 0:
                raise ParameterError(f"parameter {name}={getattr(self, name)!r} must be > 0 (an error limit)")
        if self.delta < 0:
            raise ParameterError(f"parameter delta={self.delta!r} must be >= 0 (error growth per metre)")
        if not 0.0 <= self.p <= 1.0:
            raise ParameterError(f"parameter p={self.p!r} must be in [0, 1] (a probability)")
        if self.cap < 0:
            raise ParameterError(f"parameter cap={self.cap!r} must be >= 0 (residual error after a failure)")

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    def with_overrides(self, overrides: Mapping[str, float]) -> Params:
        """A copy with some parameters replaced (names checked)."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ParameterError(f"unknown parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return replace(self, **dict(overrides))


PRESETS: dict[str, Params] = {
    "ds1": Params(alpha1=25, alpha2=15, beta1=20, beta2=25, theta=30, delta=0.001, p=0.8, cap=5),
    "ds2": Params(alpha1=20, alpha2=10, beta1=15, beta2=20, theta=20, delta=0.001, p=0.8, cap=5),
}


def get_preset(name: str) -> Params:
    try:
        return PRESETS[name]
    except KeyError:
        raise ParameterError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}") from None


def parse_overrides(items: Iterable[str]) -> dict[str, float]:
    """Parse ``["alpha1=20", "p=0.9"]`` (the CLI's ``--set``) into a dict."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ParameterError(f"--set {item!r}: expected NAME=VALUE, e.g. --set alpha1=20")
        try:
            out[name] = float(raw)
        except ValueError:
            raise ParameterError(f"--set {item!r}: value {raw.strip()!r} is not a number") from None
    return out
