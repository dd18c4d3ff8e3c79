"""The loss's terms and their weights: `--terms` parsing, the metric terms' units, the alignment stage's terms.

A term is a force term (`FORCE_TERMS`: force over time and over travel, their running integrals) or a smooth
metric (`physics.smooth_metrics.SMOOTH_METRIC_KEYS`); `author.fit.residuals` says how each enters the residuals.

How to choose: `time` alone gives the best-founded standard errors (independent samples); `travel` reads the
force at the sample where the knob first passes each position, which is piecewise linear at steep features
(the blocking wall), so it helps a far-off start but kinks the loss near the optimum. Horizons (`duration_s`)
that end before the dog teeth engage give the smoothest loss: where the sleeve meets a tooth tip the trace
bifurcates with the flank it slides down.
"""

from __future__ import annotations

import math

from physics.errors import LossError
from physics.smooth_metrics import SMOOTH_METRIC_KEYS

FORCE_TERMS = ("time", "travel", "impulse", "work")
DEFAULT_TERMS = {"time": 1.0, "travel": 1.0}
# The unit of each metric term: an error of one unit counts like a force error of 1 N all along the trace.
METRIC_UNITS = {
    "peak_sync_force_N": 1.0,
    "sync_time_s": 1.0e-3,
    "sync_impulse_Ns": 0.1,
    "release_dip_N": 1.0,
    "engage_peak_N": 1.0,
    "second_load_N": 1.0,
    "shift_time_s": 1.0e-3,
    "detent_out_peak_N": 1.0,
    "sync_position_m": 1.0e-3,
    "end_position_m": 1.0e-3,
}
# The first stage of a fit to profile targets (`fitting.run_fit`): where and how strong the features are.
ALIGN_TERMS = {
    "sync_position_m": 1.0,
    "end_position_m": 1.0,
    "peak_sync_force_N": 1.0,
    "sync_impulse_Ns": 1.0,
    "sync_time_s": 1.0,
    "detent_out_peak_N": 1.0,
}
IMPULSE_TIME_S = 0.1  # the impulse term's running integral is divided by this time: N
WORK_TRAVEL_M = 0.01  # the work term's running integral is divided by this travel: N


def parse_terms(text: str | None) -> dict[str, float]:
    """`--terms time=1,travel=0.5,sync_time_s=2`: term weights (default time=1,travel=1)."""
    if text is None:
        return dict(DEFAULT_TERMS)
    out: dict[str, float] = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        name = name.strip()
        if name not in FORCE_TERMS and name not in SMOOTH_METRIC_KEYS:
            raise LossError(f"--terms {name!r}: unknown term (terms: {', '.join((*FORCE_TERMS, *SMOOTH_METRIC_KEYS))})")
        try:
            weight = float(value) if sep else 1.0
        except ValueError:
            raise LossError(f"--terms {item!r}: the weight is not a number") from None
        if not math.isfinite(weight) or weight < 0:
            raise LossError(f"--terms {item!r}: the weight must be a number >= 0")
        out[name] = weight
    if not any(w > 0 for w in out.values()):
        raise LossError(f"--terms {text!r}: every weight is 0")
    return out
