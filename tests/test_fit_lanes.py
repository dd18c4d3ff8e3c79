"""The fit's populations run lane-last (`author.fit.population.population_residuals`): equal to the vmapped path
where the shift is not chaotic, and a point's residuals independent of the population it is in.

The problem is the first recovery case of fwd-midsize (its trace as the target, 8 tooth phases, the phases'
mean force), over a 0.3 s horizon. With the blocker ring well damped (`sync.ring_damping` 0.05, as
tests/test_batch.py) the trajectory is not chaotic and the two programs, which round differently in the last bit,
agree to 1e-9; on the library's own light damping the chatter grows that difference (docs/performance.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from profiles import resolve_profile

DURATION_S = 0.3
POINTS = 10  # two lane-last programs of 8 points x 8 phases (the second padded), two vmapped calls of 5


@pytest.fixture(scope="module")
def case():
    from author.fit.recovery import draw_cases

    return draw_cases("fwd-midsize", 1)[0]


def _problem(case, start):
    from author.fit.recovery import PHASES, case_problem, case_trace
    from physics.phases import phase_grid

    cols, _ = case_trace(case, DURATION_S)
    problem = case_problem(case, cols, start, phase_grid(PHASES), True)
    z0 = problem.transform.to_z(start.all_values())
    zs = z0[None, :] + 0.05 * np.random.default_rng(0).standard_normal((POINTS, z0.size))
    return problem, zs


def test_lane_last_population_equals_the_vmapped_one_on_a_shift_that_is_not_chaotic(case):
    from author.fit.population import lane_last_path, population_residuals

    problem, zs = _problem(case, resolve_profile("fwd-midsize").with_values({"sync.ring_damping": 0.05}))
    assert lane_last_path(problem)
    lane_last = population_residuals(problem, zs, lane_last=True)
    vmapped = population_residuals(problem, zs, lane_last=False)
    assert lane_last.shape == vmapped.shape == (POINTS, vmapped.shape[1]) and np.all(np.isfinite(lane_last))
    np.testing.assert_allclose(lane_last, vmapped, rtol=1e-9, atol=1e-9 * float(np.max(np.abs(vmapped))))


def test_a_points_lane_last_residuals_do_not_depend_on_its_population(case):
    """On the library profile as it is (chaotic): a point alone, or at another place among other points, gets
    the same residuals to the last bit (every program has the same lanes, each lane the same vector path)."""
    from author.fit.population import population_residuals

    problem, zs = _problem(case, resolve_profile("fwd-midsize"))
    full = population_residuals(problem, zs, lane_last=True)
    part = population_residuals(problem, zs[[9, 3, 0]], lane_last=True)
    np.testing.assert_array_equal(part, full[[9, 3, 0]])
    np.testing.assert_array_equal(population_residuals(problem, zs[8:9], lane_last=True)[0], full[8])
