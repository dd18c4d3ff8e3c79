"""Stability checks of a profile, beyond ranges: what would make its rendering unstable.

- The model's highest eigenfrequency against its fixed step (seed 000: `f_max * h <= 0.25`), evaluated
  along the profile's own default shift (so contact states are included).
- Stiff features against the profile's rendering limit `limits.max_stiffness`: stiffness above it
  cannot be handed to the drive's local impedance, and as force-only commands at the rig's loop period
  `T` a wall of stiffness `K` is passive only when the drive's damping `b > K T / 2 + |B|`
  (Colgate and Schenkel), which no real drive offers at these stiffnesses.
"""

from __future__ import annotations

import numpy as np

from physics.params import Problem

from .model import Profile

SAMPLE_EVERY = 25  # steps between linearisation points along the shift


def stiff_features(profile: Profile) -> dict[str, float]:
    """Stiffness each stiff feature puts at the knob, N/m, by the field that sets it."""
    v = profile.all_values()
    out = {"gate.wall_stiffness": float(v["gate.wall_stiffness"])}
    if profile.kind == "physical":
        ratio, eff = float(v["linkage.ratio"]), float(v["linkage.efficiency"])
        out["linkage.stiffness"] = float(v["linkage.stiffness"]) / (ratio * ratio * eff)
    for name, spec_value in v.items():
        if profile.kind == "behavioural" and name.endswith("stiffness") and name in profile.parameters:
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
    if profile.kind == "physical":
        problems.extend(_check_physical_step(profile))
    return problems


def _check_physical_step(profile: Profile) -> list[Problem]:
    from physics.simulate import default_maneuver, sim_input, simulate
    from physics.stability import SEED_RULE, jacobians

    h = float(profile.limits["limits.model_step"])
    sim = sim_input(profile)
    trace = simulate(sim, default_maneuver(sim, "robot"), 1.0, record=True)
    if not np.all(np.isfinite(trace.states)):
        bad = int(np.argmax(~np.all(np.isfinite(trace.states), axis=1)))
        return [
            Problem(
                "limits.model_step",
                f"{h:.3g} s: the simulation of the profile's shift diverges "
                f"after {bad * h * 1e3:.1f} ms; shorten the step or soften the stiffest contact",
            )
        ]
    idx = np.arange(0, trace.states.shape[0], SAMPLE_EVERY)
    levers = np.column_stack(
        [
            trace.columns["knob_position_m"][idx],
            np.zeros(idx.size),
            trace.columns["knob_velocity_m_s"][idx],
            np.zeros(idx.size),
        ]
    )
    eig = np.linalg.eigvals(jacobians(sim.params, sim.operating, trace.states[idx], levers))
    f_max = float(np.max(np.abs(eig.imag))) / (2.0 * np.pi)
    # Real (damping-like) eigenvalues come mostly from regularised friction, whose slope holds only within its
    # smoothing speed: beyond it the force saturates, so a too-long step chatters there rather than diverging.
    # Divergence itself is caught above; the oscillation bound is the seed's.
    if f_max * h > SEED_RULE:
        return [
            Problem(
                "limits.model_step",
                f"{h:.3g} s is too long for the model's highest eigenfrequency "
                f"{f_max:.0f} Hz along its shift (needs <= {SEED_RULE / f_max:.3g} s, seed 000's rule)",
            )
        ]
    return []
