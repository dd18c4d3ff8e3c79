"""Free parameters of a fit and the map from the optimiser's unbounded variables to values inside their ranges.

Each element of a free parameter is `theta = lower + (upper - lower) * sigmoid(z)` (a scaled logit), or, for
a positive range spanning `LOG_SPAN` or more (stiffnesses, inertias), the same on a log scale:
`theta = exp(log lower + (log upper - log lower) * sigmoid(z))`. Every `z` gives a value inside the
parameter's `[lower, upper]`, so the simulation never sees an out-of-range value. A start value on a bound
is moved `START_MARGIN` of the range inside (the logit of a bound is infinite).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from physics import GATE_PARAMS, MODEL_PARAMS, ParamSpec
from physics.errors import FreeError

LOG_SPAN = 50.0
START_MARGIN = 1.0e-3

# The default free set of each start kind, used when `--free` is absent: the parameters a knob force trace of
# one shift pins down best, one per feature of the shift and no two that only act as a product.
# Physical: travel and force scale of the linkage (ratio, efficiency), its compliance and play (second load,
# free play), the outer damping (the force while the knob moves fast), the synchronizer's friction (sync time)
# and chamfer angle (turn-back), and where the chamfers, the dog teeth and the end stop stand (the sync and
# second-bump positions, the travel into gear).
# Left out on purpose: the Coulomb frictions (near the knob's standstill while blocking the regularised friction
# kinks the loss and gives local minima a few percent off; free them by name), cone radius and half-angle (only
# mu R / sin(alpha) acts, so they trade against sync.cone_mu), the primary inertia (sync time depends on J / mu:
# it trades against sync.cone_mu), masses and contact stiffnesses (barely visible in a knob force), tables of
# many knots such as the detent curves and the pre-synchronization strut force (free them by name; each knot is
# one more dimension of a rugged loss).
DEFAULT_FREE: dict[str, tuple[str, ...]] = {
    "physical": (
        "linkage.ratio",
        "linkage.efficiency",
        "linkage.stiffness",
        "linkage.backlash",
        "linkage.outer_damping",
        "sync.cone_mu",
        "sync.chamfer_angle",
        "sync.blocker_travel",
        "sync.dog_travel",
        "sync.engaged_travel",
    ),
    # Behavioural: the engineer's words for each feature of the shift.
    "behavioural": (
        "detent.neutral_force",
        "detent.in_gear_force",
        "presync.force",
        "sync.position",
        "sync.impulse",
        "release.force",
        "second_bump.force",
        "second_bump.position",
        "end_stop.position",
        "knob.friction",
    ),
}


@dataclass(frozen=True)
class FreeParam:
    """One free parameter: its spec, where it lives (`parameters` or `gate`) and its size."""

    spec: ParamSpec
    section: str

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def shape(self) -> tuple[int, ...]:
        return self.spec.shape

    @property
    def size(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1


def _why_frozen(spec: ParamSpec) -> str:
    if spec.choices is not None:
        return f"a choice of {', '.join(spec.choices)}"
    if spec.integer:
        return "a whole number"
    if spec.increasing:
        return "knot positions of a table (free the forces at the knots instead)"
    return "fixed structure of the model"


def resolve_free(kind: str, names: Sequence[str] | None) -> tuple[FreeParam, ...]:
    """The free parameters named (or the default set of `kind` when `names` is None).

    Names are model parameters of `kind` or gate parameters (`gate.*`). Raises `FreeError` for an unknown
    name or one a fit cannot free (spec.fittable False), naming it.
    """
    pset = MODEL_PARAMS[kind]
    chosen = list(DEFAULT_FREE[kind] if names is None else names)
    if not chosen:
        raise FreeError("--free: no parameter named")
    out: list[FreeParam] = []
    for name in chosen:
        if name in pset:
            spec, section = pset[name], "parameters"
        elif name in GATE_PARAMS:
            spec, section = GATE_PARAMS[name], "gate"
        else:
            raise FreeError(f"--free {name}: unknown parameter of a {kind} profile{pset.suggest(name)}")
        if not spec.fittable:
            raise FreeError(f"--free {name}: cannot be fitted, it is {_why_frozen(spec)}")
        if any(p.name == name for p in out):
            raise FreeError(f"--free {name}: named twice")
        out.append(FreeParam(spec, section))
    return tuple(out)


@dataclass(frozen=True)
class Transform:
    """The map z (n,) <-> free parameter values, element by element. Arrays are float64 (n,)."""

    free: tuple[FreeParam, ...]
    lower: np.ndarray
    upper: np.ndarray
    log: np.ndarray  # bool: element on a log scale

    @classmethod
    def of(cls, free: tuple[FreeParam, ...]) -> Transform:
        lo = np.concatenate([np.full(p.size, p.spec.lower) for p in free])
        hi = np.concatenate([np.full(p.size, p.spec.upper) for p in free])
        log = (lo > 0.0) & (hi >= LOG_SPAN * np.where(lo > 0.0, lo, 1.0))
        return cls(free, lo, hi, log)

    @property
    def size(self) -> int:
        return int(self.lower.size)

    def labels(self) -> list[str]:
        """One label per element: `name` for scalars, `name[i]` for table elements."""
        out = []
        for p in self.free:
            out.extend([p.name] if not p.shape else [f"{p.name}[{i}]" for i in range(p.size)])
        return out

    def flatten(self, values: Mapping[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([np.asarray(values[p.name], np.float64).reshape(-1) for p in self.free])

    def to_z(self, values: Mapping[str, np.ndarray]) -> np.ndarray:
        """Unbounded variables of values inside their ranges (a value on a bound moves START_MARGIN inside)."""
        theta = self.flatten(values)
        lo, hi = self.scaled(self.lower), self.scaled(self.upper)
        u = (self.scaled(theta) - lo) / (hi - lo)
        u = np.clip(u, START_MARGIN, 1.0 - START_MARGIN)
        return np.log(u) - np.log1p(-u)

    def scaled(self, v):
        """`v` (n,) on the scale the logistic map is linear in: the log of a log-scaled value, else the value."""
        return np.where(self.log, np.log(np.where(self.log, v, 1.0)), v)

    def theta(self, z, xp=np):
        """Flat values (n,) of z (n,); `xp` is numpy or jax.numpy."""
        lo = xp.asarray(self.scaled(self.lower))
        hi = xp.asarray(self.scaled(self.upper))
        s = lo + (hi - lo) / (1.0 + xp.exp(-z))
        log = xp.asarray(self.log)
        return xp.where(log, xp.exp(xp.where(log, s, 0.0)), s)

    def dtheta_dz(self, z: np.ndarray) -> np.ndarray:
        """Derivative of each value with respect to its z (n,)."""
        u = 1.0 / (1.0 + np.exp(-z))
        span = self.scaled(self.upper) - self.scaled(self.lower)
        d = span * u * (1.0 - u)
        return np.where(self.log, self.theta(z) * d, d)

    def values(self, z, xp=np) -> dict[str, object]:
        """Free parameter values by name (scalars, or arrays of their table shape) of z (n,)."""
        flat = self.theta(z, xp)
        out = {}
        i = 0
        for p in self.free:
            out[p.name] = flat[i] if not p.shape else flat[i : i + p.size].reshape(p.shape)
            i += p.size
        return out
