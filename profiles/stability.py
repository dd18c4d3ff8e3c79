"""Stability checks of a profile, beyond ranges: what would make its rendering unstable.

- The model's highest eigenfrequency against its fixed step (`f_max * h <= 0.25`: docs/references.md [1] section 3, docs/physics.md section 5), evaluated
  along the profile's own default shift (so contact states are included).
- Stiff features against the profile's rendering limit `limits.max_stiffness`: stiffness above it
  cannot be handed to the drive's local impedance, and as force-only commands at the rig's loop period
  `T` a wall of stiffness `K` is passive only when the drive's damping `b > K T / 2 + |B|`
  (Colgate and Schenkel), which no real drive offers at these stiffnesses.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from physics import REGISTRY
from physics.errors import Problem, ProfileError

from .model import Profile

SAMPLE_EVERY = 25  # steps between linearisation points along the shift
CHECK_DURATION_S = 1.0
"""Length of the shift along which the physical model's step is checked."""
_CACHE_SIZE = 64
_verdicts: OrderedDict[str, tuple[Problem, ...]] = OrderedDict()
_verdicts_lock = threading.Lock()


def step_count(h: float, duration_s: float = CHECK_DURATION_S) -> int:
    """Model steps simulated to check a step of `h` s: the next power of two at or above `duration_s / h`.

    The simulation compiles once per step count; rounding up to powers of two bounds the compiles to eight
    over the whole range of `limits.model_step` (1e-5 .. 1e-3 s), so a stream of profiles with ever new
    steps costs at most eight compiles, not one each. Only the first `duration_s / h` steps are judged.
    """
    n = max(1, int(round(duration_s / h)))
    return 1 << (n - 1).bit_length()


def validate(profile: Profile) -> None:
    """Everything `shiftfeel validate` checks beyond the file itself: raises `ProfileError` with the problems of
    `check_stability`. The verdicts of the last 64 content hashes are kept, so a profile sent again costs nothing."""
    key = profile.content_hash
    with _verdicts_lock:
        problems = _verdicts.get(key)
        if problems is not None:
            _verdicts.move_to_end(key)
    if problems is None:
        problems = tuple(check_stability(profile))
        with _verdicts_lock:
            _verdicts[key] = problems
            while len(_verdicts) > _CACHE_SIZE:
                _verdicts.popitem(last=False)
    if problems:
        raise ProfileError(problems)


def stiff_features(profile: Profile) -> dict[str, float]:
    """Stiffness each stiff feature puts at the knob, N/m, by the field that sets it."""
    v = profile.all_values()
    out = {"gate.wall_stiffness": float(v["gate.wall_stiffness"])}
    physical_design = REGISTRY[profile.kind].physical_design
    if physical_design:
        ratio, eff = float(v["linkage.ratio"]), float(v["linkage.efficiency"])
        out["linkage.stiffness"] = float(v["linkage.stiffness"]) / (ratio * ratio * eff)
    for name, spec_value in v.items():
        if not physical_design and name.endswith("stiffness") and name in profile.parameters:
            out[name] = float(np.max(spec_value))
    return out


def check_stability(profile: Profile) -> list[Problem]:
    """Problems that would make the rendering unstable; empty when the profile is safe to render."""
    problems: list[Problem] = []
    limit = float(profile.limits["limits.max_stiffness"])
    for name, k in stiff_features(profile).items():
        if k > limit:
            problems.append(
                Problem(
                    f"parameters.{name}" if not name.startswith("gate.") else name,
                    f"puts {k:.4g} N/m at the knob, above limits.max_stiffness {limit:.4g} N/m",
                )
            )
    if REGISTRY[profile.kind].physical_design:
        problems.extend(_check_physical_step(profile))
    return problems


def _check_physical_step(profile: Profile) -> list[Problem]:
    from physics.simulate import default_maneuver, sim_input, simulate
    from physics.stability import OSCILLATION_STEP_RULE, jacobians

    h = float(profile.limits["limits.model_step"])
    sim = sim_input(profile)
    n = max(1, int(round(CHECK_DURATION_S / h)))
    trace = simulate(sim, default_maneuver(sim, "robot"), step_count(h) * h, record=True)
    states = trace.states[:n]
    columns = {name: values[:n] for name, values in trace.columns.items()}
    if not np.all(np.isfinite(states)):
        bad = int(np.argmax(~np.all(np.isfinite(states), axis=1)))
        return [
            Problem(
                "limits.model_step",
                f"{h:.3g} s: the simulation of the profile's shift diverges "
                f"after {bad * h * 1e3:.1f} ms; shorten the step or soften the stiffest contact",
            )
        ]
    idx = np.arange(0, states.shape[0], SAMPLE_EVERY)
    # Padded with the first point to a length that depends only on the step count: one compile per bucket.
    padded = np.zeros(-(-step_count(h) // SAMPLE_EVERY), dtype=np.int64)
    padded[: idx.size] = idx
    levers = np.column_stack(
        [
            columns["knob_position_m"][padded],
            np.zeros(padded.size),
            columns["knob_velocity_m_s"][padded],
            np.zeros(padded.size),
        ]
    )
    eig = np.linalg.eigvals(jacobians(sim.params, sim.operating, states[padded], levers)[: idx.size])
    f_max = float(np.max(np.abs(eig.imag))) / (2.0 * np.pi)
    # Real (damping-like) eigenvalues come mostly from regularised friction, whose slope holds only within its
    # smoothing speed: beyond it the force saturates, so a too-long step chatters there rather than diverging.
    # Divergence itself is caught above; the oscillation bound is that of docs/references.md [1].
    if f_max * h > OSCILLATION_STEP_RULE:
        return [
            Problem(
                "limits.model_step",
                f"{h:.3g} s is too long for the model's highest eigenfrequency "
                f"{f_max:.0f} Hz along its shift (needs <= {OSCILLATION_STEP_RULE / f_max:.3g} s: "
                f"a fixed step keeps f h <= {OSCILLATION_STEP_RULE:g})",
            )
        ]
    return []
