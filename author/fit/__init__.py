"""Fitting profiles to target shifts, and parameter studies of one shift.

A fit (`build_problem`, `run_fit`) moves a profile's free parameters (`resolve_free`, `DEFAULT_FREE`) until its
simulated knob force matches the targets (`parse_targets`: recorded traces or other profiles), by
Levenberg-Marquardt on forward-mode Jacobians (`levenberg_marquardt`) or, for chaotic shifts, on batched
populations of simulations (`population_lm`); `analyse`, `summary` and `write_report` say how well the values
are determined. Studies (`sensitivity`, `monte_carlo`, `sweep`) differentiate or batch one shift. The package
imports JAX: command modules import it inside `run`, never at module level.
"""

from .analysis import Analysis as Analysis
from .analysis import analyse as analyse
from .fitting import FitResult as FitResult
from .fitting import fitted_profile as fitted_profile
from .fitting import run_fit as run_fit
from .optimizer import LMResult as LMResult
from .optimizer import levenberg_marquardt as levenberg_marquardt
from .population import population_lm as population_lm
from .population import smoothed_jacobian as smoothed_jacobian
from .problem import FitProblem as FitProblem
from .problem import alignment_problem as alignment_problem
from .problem import build_problem as build_problem
from .report import summary as summary
from .report import write_report as write_report
from .sensitivities import sensitivity as sensitivity
from .studies import monte_carlo as monte_carlo
from .studies import sweep as sweep
from .targets import Target as Target
from .targets import parse_targets as parse_targets
from .terms import parse_terms as parse_terms
from .transforms import DEFAULT_FREE as DEFAULT_FREE
from .transforms import resolve_free as resolve_free
