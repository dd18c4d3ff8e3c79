"""Offline drivers of the knob: what moves the lever in a simulation.

- `PositionManeuver`: the knob follows a time series (what the rig does: the hand moves, the model answers).
- `ForceManeuver`: a knob force ramped up in `ramp_s` and held; the knob (outer mass) moves under it. Like a
  hand (or a throttled shift cylinder) the push fades with knob speed, to zero at `free_speed_m_s`, so the
  knob does not slam through neutral; whenever the knob is held (blocking) the force is the full push.
- `RobotManeuver`: the open-loop robot driver of shift-quality testing (docs/references.md [2]): an actuator with a
  trapezoidal velocity profile pushes the knob through a spring-damper; spring rate and speed set the
  force level.

Each manoeuvre gives, per step, the force applied to the knob as a function of time and the knob
state (`applied_force`), or a prescribed knob state (`PositionManeuver`). Numbers are arguments (JAX
arrays), so a new push force or spring rate does not recompile.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from . import jaxconfig  # noqa: F401  (float64)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ForceManeuver:
    """Constant knob force after a linear ramp, fading with forward knob speed.

    push_force_N: N (+ towards the target gear); ramp_s: s; free_speed_m_s: knob speed at which the push
    has faded to zero (a hand cannot push harder than it can follow).
    """

    push_force_N: jax.Array | float = 80.0
    ramp_s: jax.Array | float = 0.02
    free_speed_m_s: jax.Array | float = 0.4

    def applied_force(self, t, x, v):
        del x
        fade = jnp.clip(1.0 - v / self.free_speed_m_s, 0.0, 1.0)
        return self.push_force_N * jnp.clip(t / self.ramp_s, 0.0, 1.0) * fade


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class RobotManeuver:
    """Velocity-profile actuator pushing the knob through a spring-damper (docs/references.md [2]: the open-loop robot).

    The actuator starts at the knob's start position, accelerates at `accel_m_s2` to `speed_m_s`, and stops
    at `target_m` (the gear position plus an over-travel that preloads the spring).
    """

    start_m: jax.Array | float = -0.054
    target_m: jax.Array | float = 0.070
    speed_m_s: jax.Array | float = 0.3
    accel_m_s2: jax.Array | float = 8.0
    spring_N_per_m: jax.Array | float = 2500.0
    damping_Ns_per_m: jax.Array | float = 15.0

    def actuator(self, t):
        """Actuator position and velocity at time t (trapezoidal profile, no overshoot)."""
        distance = self.target_m - self.start_m
        t_acc = self.speed_m_s / self.accel_m_s2
        # Distance covered at time t along a trapezoid, clipped at the target.
        s_acc = 0.5 * self.accel_m_s2 * jnp.minimum(t, t_acc) ** 2
        s_cruise = self.speed_m_s * jnp.maximum(t - t_acc, 0.0)
        s = jnp.minimum(s_acc + s_cruise, distance)
        v = jnp.where(s < distance, jnp.where(t < t_acc, self.accel_m_s2 * t, self.speed_m_s), 0.0)
        return self.start_m + s, v

    def applied_force(self, t, x, v):
        xa, va = self.actuator(t)
        return self.spring_N_per_m * (xa - x) + self.damping_Ns_per_m * (va - v)


@dataclass(frozen=True)
class PositionManeuver:
    """Prescribed knob positions, one per model step: positions_m (n,), velocities_m_s (n,)."""

    positions_m: np.ndarray
    velocities_m_s: np.ndarray

    @classmethod
    def from_samples(cls, time_s: np.ndarray, position_m: np.ndarray, dt: float, duration_s: float | None = None):
        """Resample a recorded knob trace to the model step (linear interpolation, velocity by central differences)."""
        time_s = np.asarray(time_s, np.float64)
        position_m = np.asarray(position_m, np.float64)
        end = time_s[-1] if duration_s is None else min(duration_s, time_s[-1])
        n = int(round((end - time_s[0]) / dt)) + 1
        grid = time_s[0] + dt * np.arange(n)
        x = np.interp(grid, time_s, position_m)
        v = np.gradient(x, dt) if n > 1 else np.zeros(1)
        return cls(positions_m=x, velocities_m_s=v)
