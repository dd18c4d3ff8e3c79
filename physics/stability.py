"""Eigenfrequencies of the linearised model and the largest stable fixed step.

docs/references.md [1] bounds the highest eigenfrequency of its real-time model at 250 Hz for a 1 kHz step, i.e.
`f_max * h <= 0.25`; semi-implicit Euler itself is stable for an undamped mode while `w h < 2`.
Both are reported; the validator uses the paper's (more conservative) rule (docs/physics.md section 5).
"""

from __future__ import annotations

import jax
import numpy as np

from . import jaxconfig  # noqa: F401  (float64)

OSCILLATION_STEP_RULE = 0.25  # f_max * h, docs/references.md [1]: 250 Hz at 1 ms


@jax.jit
def jacobians(params, operating, states, levers):
    """d(state derivative)/d(state) of the physical model at many states. Shapes (n, S), (n, 4) -> (n, S, S)."""
    from .physical import state_derivative

    return jax.vmap(jax.jacfwd(state_derivative, argnums=2), in_axes=(None, None, 0, 0))(
        params, operating, states, levers
    )


def eigen_report(derivative_fn, state, step_s: float) -> dict[str, float]:
    """Highest oscillation frequency (Hz), fastest mode (1/s), the largest stable steps, and whether `step_s` keeps
    both the paper's bound on oscillation (`f h <= 0.25`) and explicit stability (`|lambda| h < 2`)."""
    eig = np.linalg.eigvals(np.asarray(jax.jacfwd(derivative_fn)(state)))
    f = float(np.max(np.abs(eig.imag))) / (2.0 * np.pi)
    rate = float(np.max(np.abs(eig)))
    largest = 2.0 / rate if rate > 0 else float("inf")
    bound = OSCILLATION_STEP_RULE / f if f > 0 else float("inf")
    return {
        "highest_eigenfrequency_Hz": f,
        "fastest_rate_per_s": rate,
        "largest_stable_step_s": largest,
        "oscillation_bound_step_s": bound,
        "step_s": step_s,
        "ok": bool(step_s <= min(largest, bound)),
    }


def physical_report(params: dict, operating: dict, state, lever, step_s: float) -> dict[str, float]:
    """`eigen_report` of the physical plane model at one state and knob state."""
    from .physical import state_derivative

    return eigen_report(lambda s: state_derivative(params, operating, s, lever), state, step_s)
