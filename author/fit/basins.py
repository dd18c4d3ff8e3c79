"""A global stage sized to the problem: screen the box on batched populations, pick distinct basins.

The population fit from the library start can stop in a far local minimum (a stiffness traded against a ratio
and the backlash, a blocking wall that stands elsewhere) while the truth lies lower on the same objective
(docs/performance.md, "Why recovery cases fail"). The truth of such a case lies within a box of each free value
times `1 +- SCREEN_BOX` around the start; a few hundred simulations of that box, batched, are cheap beside the
thousands a fit takes. So the box is screened with a seeded scrambled Sobol set (`SCREEN_PER_DIM` points per
free value), the points are ranked on the first stage's objective, and the best points that lie apart from every
better one (`BASIN_RADIUS` in the box's own units) are the starts of the fit's runs (`fitting.run_fit`,
`search="basins"`), the library start's own run first.
"""

from __future__ import annotations

import math

import numpy as np

from .population import _named, feasible, population_residuals
from .problem import FitProblem

SCREEN_PER_DIM = 32  # screened points per free value (rounded up to a power of 2, the Sobol set's balance)
SCREEN_BOX = 0.45  # the box: each free value times 1 +- this (of this times 5 % of its range near 0)
BASIN_RADIUS = 0.25  # a point starts a run only when its RMS distance to every better start exceeds this (box units)
BASIN_RUNS = 4  # runs from screened points, besides the library start's own run
ABANDON_FACTOR = 10.0  # a run whose loss after its stages is this many times the lowest run's ends there


def screen_points(
    problem: FitProblem, z0: np.ndarray, *, per_dim: int = SCREEN_PER_DIM, box: float = SCREEN_BOX, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """`(zs (K, n), u (K, n))`: a seeded scrambled Sobol set of K = `per_dim` * n points (rounded up to a power
    of 2) over each free value times `1 +- box` around z0 (of `box` times 5 % of its range where the value is
    near 0), inside the ranges; `u` are the points in the box's units ([-1, 1] along each value)."""
    from scipy.stats import qmc

    tr = problem.transform
    z0 = np.asarray(z0, np.float64)
    n = z0.size
    theta = tr.theta(z0)
    lo, hi = tr.lower, tr.upper
    half = np.where(np.abs(theta) < 1e-12, box * 0.05 * (hi - lo), box * np.abs(theta))
    m = max(1, math.ceil(math.log2(max(2, per_dim * n))))
    u = 2.0 * qmc.Sobol(d=n, scramble=True, rng=np.random.default_rng(seed)).random_base2(m) - 1.0
    draws = np.clip(theta[None, :] + u * half[None, :], lo + 1e-6 * (hi - lo), hi - 1e-6 * (hi - lo))
    zs = np.stack([tr.to_z(tr.values(np.zeros(n)) | _named(tr, d)) for d in draws])
    return zs, (draws - theta[None, :]) / half[None, :]


def distinct_basins(u: np.ndarray, losses: np.ndarray, count: int, radius: float = BASIN_RADIUS) -> list[int]:
    """Indices of up to `count` points, lowest loss first, each farther than `radius` (RMS over the coordinates
    of `u` (K, n)) from every one picked before it; points of non-finite loss are never picked."""
    picked: list[int] = []
    for k in np.argsort(losses, kind="stable"):
        if len(picked) == count or not np.isfinite(losses[k]):
            break
        if all(np.sqrt(np.mean((u[k] - u[j]) ** 2)) > radius for j in picked):
            picked.append(int(k))
    return picked


def screen_search(
    problem: FitProblem, z0: np.ndarray, *, runs: int = BASIN_RUNS, seed: int = 0, **options
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(starts (r, n), points (K, n), losses (K,))`: `screen_points` evaluated on `problem` in one batched
    population (infinite loss where not finite or not `feasible`), and the starts of up to `runs` distinct
    basins among them (`distinct_basins`), the lowest first."""
    zs, u = screen_points(problem, z0, seed=seed, **options)
    rs = population_residuals(problem, zs)
    losses = np.einsum("ij,ij->i", rs, rs)
    losses = np.where(np.isfinite(losses) & feasible(problem, zs), losses, np.inf)
    picked = distinct_basins(u, losses, runs)
    return zs[picked], zs, losses
