"""The stall census: the p99 floor replays recorded gaps exactly; a real census records only what it should."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.config import load_config
from runtime.stall_census import StallCensus, measure_stalls, merged, tick_p99_floor_us


def census(window_ns: tuple[int, int], gaps: list[tuple[int, int]]) -> StallCensus:
    starts = np.array([g[0] for g in gaps], dtype=np.int64)
    lengths = np.array([g[1] for g in gaps], dtype=np.int64)
    return StallCensus(np.array([window_ns], dtype=np.int64), starts, lengths, 5.0, {"applied": [], "refused": []})


def test_without_gaps_the_floor_is_the_work_itself():
    assert tick_p99_floor_us(census((0, 10**9), []), 46.0) == 46.0


def test_periodic_gaps_stretch_the_share_of_starts_that_run_into_one():
    # a 200 us gap every 1 ms: of the 800 us running in each period, starts in the last 100 us before a gap
    # (12.5 %) take 100 + 200 us, the others 100 us
    gaps = [(k * 1_000_000 + 800_000, 200_000) for k in range(1000)]
    c = census((0, 10**9), gaps)
    assert tick_p99_floor_us(c, 100.0, q=50.0) == 100.0
    assert tick_p99_floor_us(c, 100.0, q=99.0) == 300.0
    assert c.summary()["gaps_per_s"][">=100us"] == 1000.0
    assert c.summary()["lost_fraction"] == pytest.approx(0.2)


def test_rare_gaps_stay_out_of_the_p99():
    # one 1 ms gap every 100 ms: about 0.1 % of starts meet it
    c = census((0, 10**9), [(k * 100_000_000 + 50_000_000, 1_000_000) for k in range(10)])
    assert tick_p99_floor_us(c, 100.0) == 100.0
    assert tick_p99_floor_us(c, 100.0, q=100.0) == pytest.approx(1100.0, abs=0.5)


def test_a_gap_inside_the_stretched_work_stretches_it_again():
    # a start just before the first gap ends after 750 us, inside the second's start: 100 + 200 + 300 us
    c = census((0, 2_000_000), [(500_000, 200_000), (750_000, 300_000)])
    assert tick_p99_floor_us(c, 100.0, q=100.0) == pytest.approx(600.0, abs=0.5)


def test_merged_census_keeps_every_window_and_gap():
    a = census((0, 10**6), [(10, 6000)])
    b = census((2 * 10**6, 3 * 10**6), [(2 * 10**6 + 5, 7000)])
    m = merged([a, b])
    assert m.windows_ns.shape == (2, 2) and m.sampled_s == pytest.approx(2e-3)
    assert m.gap_ns.tolist() == [6000, 7000]


def test_a_real_census_records_gaps_within_its_windows_only():
    cfg = load_config(None, {})
    c = measure_stalls(cfg, 0.4, width_s=0.05, window_s=0.1)
    assert c.windows_ns.shape == (4, 2)
    spans = c.windows_ns[:, 1] - c.windows_ns[:, 0]
    assert np.all(spans >= 50_000_000)
    assert np.all(c.gap_ns >= 5_000)
    window = np.searchsorted(c.windows_ns[:, 0], c.gap_start_ns, side="right") - 1
    assert np.all(window >= 0) and np.all(c.gap_start_ns + c.gap_ns <= c.windows_ns[window, 1])
    summary = c.summary()
    assert summary["sampled_s"] == pytest.approx(0.2, abs=0.01) and 0.0 <= summary["lost_fraction"] < 1.0
    assert set(c.realtime) == {"applied", "refused"}


def test_census_width_must_fit_its_window():
    with pytest.raises(ValueError, match="width"):
        measure_stalls(load_config(None, {}), 1.0, width_s=1.0, window_s=1.0)


def test_self_test_verdict_weighs_the_runtime_and_the_bare_loop_and_names_its_figure():
    from runtime.selftest import verdict

    holds, why, decided = verdict(0.0002, 0.0, 100.0, 1000.0, 0)
    assert holds and decided["name"] == "runtime loop missed deadlines" and "closest" in why
    # a short runtime run that missed little on a machine whose bare loop stalls: does not hold, says why
    holds, why, decided = verdict(0.0005, 0.03, 300.0, 1000.0, 0)
    assert not holds and decided == {"name": "bare loop missed deadlines", "value": 0.03, "limit": 0.001}
    assert why.startswith("bare loop missed deadlines 3.00% (limit 0.10%)")
    holds, why, decided = verdict(0.054, 0.0, 300.0, 1000.0, 0)  # the runtime loop's own 5.4 %
    assert not holds and decided["name"] == "runtime loop missed deadlines" and "does not fit" in why
    holds, _, decided = verdict(0.0, 0.0, 300.0, 1000.0, 3)
    assert not holds and decided["name"] == "clamped catch-up ticks"
    holds, why, _ = verdict(0.0, 0.0, 300.0, 1000.0, 0, fault="feedback stale for 52 ms")
    assert not holds and why == "the runtime loop faulted: feedback stale for 52 ms"
