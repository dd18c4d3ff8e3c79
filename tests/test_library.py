"""The physical stock library: each profile's metrics differ from the default in the direction its description
promises (the behavioural library's directions are in tests/test_behavioural.py).

Metrics are means over 15 initial dog-tooth phases of the profile's own 1-2 shift with the robot manoeuvre,
as `shiftfeel simulate NAME --phases 15` reports them.
"""

from __future__ import annotations

import numpy as np
import pytest

from physics.phases import phase_grid, simulate_phases
from physics.simulate import default_maneuver, sim_input
from profiles import resolve_profile

PHYSICAL = ("fwd-midsize", "rwd-sports", "truck-heavy", "worn-synchro", "cable-shifter")


@pytest.fixture(scope="module")
def metrics() -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for name in PHYSICAL:
        sim = sim_input(resolve_profile(name))
        out[name] = simulate_phases(sim, default_maneuver(sim, "robot"), phase_grid(15), 1.0)
    return out


def _mean(metrics, name: str, key: str) -> float:
    return float(np.mean(metrics[name][key]))


def test_every_physical_profile_completes_its_shift(metrics):
    for name in PHYSICAL:
        assert np.all(np.isfinite(metrics[name]["shift_time_s"])), name


def test_sports_shift_is_shorter_and_truck_sync_longer(metrics):
    assert _mean(metrics, "rwd-sports", "shift_time_s") < 0.85 * _mean(metrics, "fwd-midsize", "shift_time_s")
    assert _mean(metrics, "truck-heavy", "sync_time_s") > 1.2 * _mean(metrics, "fwd-midsize", "sync_time_s")


def test_worn_synchro_clashes_or_nibbles_over_tooth_phases(metrics):
    worn, base = metrics["worn-synchro"], metrics["fwd-midsize"]
    assert np.mean(worn["clash"]) > 0.0 or np.mean(worn["nibble_count"]) > 2.0 * np.mean(base["nibble_count"])
    assert np.mean(base["clash"]) == 0.0
    # the tooth phase matters: the worn synchro's engagement differs from phase to phase
    assert np.ptp(worn["second_load_N"]) > 0.0


def test_cable_shifter_has_the_larger_second_load_ratio(metrics):
    cable = _mean(metrics, "cable-shifter", "second_load_ratio")
    assert cable > 1.15 * _mean(metrics, "fwd-midsize", "second_load_ratio")
    assert _mean(metrics, "cable-shifter", "peak_sync_force_N") < _mean(metrics, "fwd-midsize", "peak_sync_force_N")
