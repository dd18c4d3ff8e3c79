"""Where a trace is sampled for the residuals: window means over time, the travel grid, the running work.

The same functions lay out the target's samples (numpy, once) and the fitted profile's (JAX, in the loss).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from physics.errors import LossError

TIME_STEP_S = 1.0e-3  # the window of the force-over-time samples
TRAVEL_POINTS = 60  # positions of the force-over-travel samples
TRAVEL_MARGIN_M = 0.001  # the travel grid stays this far inside the knob's start and its shortest end


def window_mean(force, stride: int):
    """Means of `force` (..., n) over consecutive windows of `stride` samples: (..., n // stride)."""
    k = force.shape[-1] // stride
    return force[..., : k * stride].reshape(*force.shape[:-1], k, stride).mean(axis=-1)


def travel_grid(x: np.ndarray, label: str) -> np.ndarray:
    """`TRAVEL_POINTS` knob positions (m) over the travel every phase of a target's knob trace `x` (P, n) covers."""
    lo = float(np.max(x[:, 0])) + TRAVEL_MARGIN_M
    hi = float(np.min(np.max(x, axis=1))) - TRAVEL_MARGIN_M
    if hi <= lo:
        raise LossError(f"target {label}: the knob does not travel; drop the travel term (--terms time=1)")
    return np.linspace(lo, hi, TRAVEL_POINTS)


def cumulative_work(force, grid):
    """Cumulative work along the travel grid (trapezoids of the force at first crossing): (..., K) N m."""
    dx = grid[1:] - grid[:-1]
    steps = 0.5 * (force[..., 1:] + force[..., :-1]) * dx
    return jnp.concatenate([jnp.zeros(force.shape[:-1] + (1,)), jnp.cumsum(steps, axis=-1)], axis=-1)
