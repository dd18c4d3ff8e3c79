"""The population fit's coarse-to-fine local stage (`population.coarse_to_fine`) on a loss rough below its scale.

A least-squares problem in two values whose residuals are linear plus a ripple far shorter than the 1 % central
difference (the chaos the phases' mean keeps, in miniature): the smoothed LM at `REL_STEP` sees the ripple's
slope and stops far from the minimum, the coarse-to-fine runs follow the way down to it.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from author.fit import population

TRUTH = np.array([1.0, 2.0])
START = np.array([1.3, 1.5])  # 30 % and 25 % off, as the battery's cases
A = np.array([[1.0, 0.3], [0.2, 1.0], [0.5, -0.4], [-0.3, 0.6], [0.8, 0.1], [0.1, 0.9]])
RIPPLE = 0.04  # residual units: the ripple's amplitude
WAVE = 2.0e-3  # the ripple's wavelength in the values, a tenth of the fine difference step at these values


def _rough(zs: np.ndarray) -> np.ndarray:
    zs = np.atleast_2d(zs)
    lin = (zs - TRUTH[None, :]) @ A.T
    phase = 2.0 * np.pi * zs @ np.array([1.0, 0.7]) / WAVE
    return lin + RIPPLE * np.sin(phase[:, None] + np.arange(A.shape[0])[None, :])


@pytest.fixture
def rough_problem(monkeypatch):
    """A stand-in problem whose z are the values themselves, its residuals `_rough`."""
    transform = SimpleNamespace(
        theta=lambda z: np.asarray(z, np.float64),
        dtheta_dz=lambda z: np.ones_like(np.asarray(z, np.float64)),
        lower=np.zeros(2),
        upper=np.full(2, 10.0),
    )
    monkeypatch.setattr(population, "population_residuals", lambda problem, zs, **_: _rough(zs))
    monkeypatch.setattr(population, "feasible", lambda problem, zs: np.ones(len(np.atleast_2d(zs)), bool))
    return SimpleNamespace(transform=transform)


def _error(z: np.ndarray) -> float:
    return float(np.max(np.abs(z / TRUTH - 1.0)))


def test_coarse_to_fine_follows_the_way_down_that_the_fine_differences_lose(rough_problem):
    fine = population.population_lm(rough_problem, START, max_iterations=20)
    assert _error(fine.z) > 0.05, "the fine differences alone should stop in the ripple"
    runs = population.coarse_to_fine(rough_problem, START, max_iterations=20)
    assert all(b.loss <= a.loss for a, b in zip(runs, runs[1:], strict=False))  # each run from the last one's end
    assert [r.iterations > 0 for r in runs] == [True] * (len(population.COARSE_STEPS) + 1)
    assert runs[-1].loss < fine.loss
    assert _error(runs[-1].z) < 0.02
    # the last run is at the fine step, whose Jacobian the report's covariance takes
    h = population.difference_steps(rough_problem, runs[-1].z)
    np.testing.assert_allclose(h, population.REL_STEP * runs[-1].z)
