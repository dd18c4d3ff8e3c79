"""What a fit runs when the user does not say: the method per start and targets, the global stage per method.

The one home of the choice that `shiftfeel fit`, the studio's Fit tab, the recovery battery and the fit benchmark
share. A physical start fitted to traces only takes the population fit (its chattering ring makes exact tangents
explode) with the screened basin stage (`basins.py`; what it recovers of the battery: docs/performance.md, "The
local stage's last percent"; the choice: docs/decisions.md, "A screened basin stage, the default"). Everything
else takes the exact forward-mode fit, which has one run from the start and no global stage; a population fit the
user asks for elsewhere (a profile target, a behavioural start) has one run unless told: the basin stage is
measured on trace fits of physical starts only.
"""

from __future__ import annotations

from collections.abc import Sequence

from physics import REGISTRY
from physics.errors import UsageError

# The global stages a user chooses from (`shiftfeel fit --search`): the screened basins (the population fit's
# default), one run from the start (its seeded populations first with the population method), the multi-start.
SEARCHES = ("basins", "single", "multistart")
# Stages for the library and the benchmarks only: "cma" (an evolution strategy in place of the seeded populations,
# `population.cma_search`) and "none" (no derivative-free stage at all).
LIBRARY_SEARCHES = (*SEARCHES, "cma", "none")


def default_method(kind: str, targets: Sequence) -> str:
    """The population fit for a start of a physical kind (`kind`, the profile's) fitted to traces only (no target
    `is_profile`): "population"; else "exact"."""
    physical = REGISTRY[kind].physical_design
    return "population" if physical and not any(t.is_profile for t in targets) else "exact"


def default_search(method: str, kind: str, targets: Sequence) -> str:
    """The global stage a fit by `method` of a start of `kind` to `targets` runs unless told: "basins" where the
    population fit is the default (`default_method`: a physical start, traces only), "single" otherwise."""
    return "basins" if method == "population" and default_method(kind, targets) == "population" else "single"


def resolve_search(method: str, search: str | None, kind: str, targets: Sequence) -> str:
    """`search`, or `default_search` for None; a global stage other than "single" needs the population method
    (UsageError naming it otherwise, or naming an unknown stage)."""
    if search is None:
        return default_search(method, kind, targets)
    if search not in LIBRARY_SEARCHES:
        raise UsageError(f"--search {search}: unknown global stage (one of {', '.join(SEARCHES)})")
    if method != "population" and search != "single":
        raise UsageError(f"--search {search} applies to --method population only (the method here is {method})")
    return search


def max_runs(search: str) -> int:
    """The most runs of the fit's stages `search` makes (a progress bar's scale): the start's and the others'."""
    if search == "basins":
        from .basins import BASIN_RUNS

        return 1 + BASIN_RUNS
    if search == "multistart":
        from .population import MULTISTART_RUNS

        return MULTISTART_RUNS
    return 1
