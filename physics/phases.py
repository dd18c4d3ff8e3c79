"""Tooth-phase studies of one shift: the same shift from many initial dog-tooth phases through the batch engine.

The engagement teeth's relative angle at the start of a shift is random in a real gearbox; its spread decides the
second load (`docs/references.md` [2] runs 15 phases across one pitch).
"""

from __future__ import annotations

import numpy as np

from .batch import Lanes, run_lanes
from .simulate import SimInput, setup_arrays


def phase_lanes(sim: SimInput, phases: np.ndarray):
    """Lanes of the batch engine for one run over many initial tooth phases: `lanes_of(start, stop)`."""
    phases = np.asarray(phases, np.float64)
    setup = np.asarray(setup_arrays(sim.setup))
    params = {k: np.asarray(v) for k, v in sim.params.items()}
    operating = {k: np.asarray(v) for k, v in sim.operating.items()}

    def lanes_of(start: int, stop: int) -> Lanes:
        n = stop - start
        rep = lambda v: np.broadcast_to(v, (n, *np.shape(v)))  # noqa: E731
        op = {k: rep(v) for k, v in operating.items()}
        op["operating.tooth_phase"] = phases[start:stop]
        return Lanes({k: rep(v) for k, v in params.items()}, op, rep(setup))

    return lanes_of


def simulate_phases(sim: SimInput, maneuver, phases: np.ndarray, duration_s: float = 1.0) -> dict[str, np.ndarray]:
    """Metrics of one shift over many initial tooth phases, through the batch engine (`physics.batch`: vmapped
    chunks on every core or device). Returns metric -> (n_phases,)."""
    n_steps = int(round(duration_s / sim.dt))
    phases = np.asarray(phases, np.float64).reshape(-1)
    return run_lanes(sim.kind, sim.gate, maneuver, n_steps, sim.dt, phases.size, phase_lanes(sim, phases))


def phase_grid(n: int) -> np.ndarray:
    """n tooth phases spread evenly over one pitch (docs/references.md [2] uses 15)."""
    return (np.arange(n) + 0.5) / n
