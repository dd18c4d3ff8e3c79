"""Rig against model: replay the knob motion a rig recorded through the offline model and compare metrics.

The offline prediction is the model itself (`physics.render.Renderer`, the same JAX code the rig renders)
run on the knob positions and velocities the rig recorded, tick by tick at the rig's rate, from the
model's initial state (neutral, idle input speed, the vehicle at the profile's `operating.vehicle_speed`).
It is like for like when the rig started the profile from that initial state too: the loop does so when
the new profile is of another kind than the one before (a profile of the same kind continues the model
state), so a demo alternates kinds. The first tick of the new profile is found in the telemetry: the
physical model has a sleeve signal (`sleeve_m`), the behavioural one has none (NaN).

After an overrun the loop advances the model by the elapsed periods in one tick (the lever interpolated from
the previous sample), within its catch-up bound and time budget; each record carries the number of model
ticks the loop ran (`model_ticks`), and the replay runs exactly as many, the same way.

**Metrics compared** (per synchronization, then averaged over the synchronizations of a profile's turn).
A position-driven replay reproduces the motion, so metrics of the motion itself (shift time, travel) would
agree trivially and are left out; what the model predicts is the force the hand needs along that motion, so
the comparison uses the force metrics of the blocking phase (phase 4 of both kinds, definitions of
`physics.metrics`):

- `sync_impulse_Ns`: integral of the knob force towards the target gear over the blocking phase;
- `sync_time_s`: duration of the blocking phase;
- `mean_sync_force_N`: their ratio, the force the hand holds against the blocker;
- `peak_sync_force_N`: the largest force while blocking, as the largest mean over 5 ms (`PEAK_WINDOW_SAMPLES`
  records, both sides alike), so that one or two ticks do not make the peak, taken once the knob has arrived
  at the blocker: from `ARRIVAL_S` after the blocking phase starts to its end, over the same records on both
  sides (the phase signals of the two sides agree record for record: the replay ticks the rig's model).

**The knob's arrival at the blocker** is a momentum exchange of a few milliseconds between the lever and the
blocking wall. The model samples it at the ticks (the wall's force at a tick, partly penetrated at arrival
speed, against an inertia term from 1 ms velocity samples) as a spike of one to four ticks of up to 1.5
times the hand's final push, whose size depends on the arrival speed and on where the impact falls inside a
tick; the load cell, behind the lever's inertia and the hand's compliance, shows none of it. Its largest 5 ms
mean within the first 14 ms of blocking reaches most of the push's peak on the model's side, and more with
a faster arrival or one the loop missed (docs/performance.md, the demo's comparison). The peak therefore
starts `ARRIVAL_S` (10 ms: twice the window, past every spike measured) after the blocking phase does; the
impulse, time and mean keep the whole phase (the spike's impulse is a few per cent of a synchronization's).

**Missed periods.** A synchronization whose arrival the loop missed a period in (from
`PEAK_WINDOW_SAMPLES` records before the blocking phase to `ARRIVAL_S` after its start: the lever then
hit the wall under a command rendered before it, and the model caught up on interpolated positions) is left
out of the means and counted (`left_out_syncs`, `missed_period_at_arrival`); a missed period is a record
whose deadline (`time_s` less `lateness_us`) is more than one period after the previous one's, or that ran
other than one model tick. Missed periods later in the blocking phase keep the synchronization: the rig held
its wall locally and both sides render the catch-up alike (measured within 1.4 % with a 55 ms stall inside
the blocking phase). The demo waits for at least one synchronization the comparison keeps
(`rig_synchronizations`).

**Lost telemetry.** The replay can only tick the records it has: after a record the author did not receive
(a gap in `seq`; Zenoh drops telemetry under congestion rather than stall the rig), its model has skipped
ticks the rig's ran and its state differs (a wall that holds longer, a synchronization the rig never had).
A synchronization that ends after a turn's first lost record (all of them when records were lost just
before the turn's first tick) is left out and counted (`left_out_syncs`, `telemetry_lost`).

**The drive's force bandwidth.** The load cell measures the hand, and the drive's force loop sees it through
the load cell, read once per feedback period (1 ms) and held, and acts through the motor's first-order
bandwidth (`runtime.AxisPlant.bandwidth_Hz`). The model's knob force, sampled at the ticks,
has at the chamfer impact a spike of one or two ticks (the mechanism's force at a tick against an inertia
term estimated from 1 ms velocity samples) that the lever never transmits to the hand. The offline force is
therefore passed through the same loop before any metric is taken (`drive_force_filter`: first order, the
hold's mean delay of half a period plus the motor's time constant; unit gain, so a window's impulse changes
only by the force it delays across the window's ends). The filter keeps 78 % of a one-tick spike, the 5 ms
window most of the rest; the knob's arrival at the blocker, longer than a tick, is left out of the peak.

The rig's force is its load cell (the hand's force on the knob, `load_x_N`); the model's is its knob force:
the mechanism's force at each recorded state plus the knob's mass (which the drive renders) times the recorded
acceleration, as the offline simulation of a position manoeuvre has it. Each side uses its own phase signal.
The direction towards the target gear is the sign of the knob position during blocking (synchronization
happens on the target's side of neutral).
A synchronization is a blocking phase of at least `MIN_SYNC_S` (shorter ones are chamfer touches while the
knob passes the ring on its way to or from neutral, not a synchronization). One that starts within
`SETTLE_S` of the profile change (the crossfade from the previous profile) or is cut off by the end of the
turn is left out. Rig and offline synchronizations are paired by overlapping blocking intervals; the
metrics are averaged over the pairs, and a synchronization seen on one side only is counted (`unpaired`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from physics import REGISTRY
from profiles import RIG_STATES, Profile

COMPARED_METRICS = ("sync_impulse_Ns", "sync_time_s", "mean_sync_force_N", "peak_sync_force_N")
REPORTED_METRICS = COMPARED_METRICS
LEFT_OUT = "shift time and knob travel: the replay reproduces the recorded motion, so they agree by construction"
LOAD_CELL_PERIOD_S = 1e-3  # the virtual drive reads the load cell once per 1 ms chunk and holds it
BLOCKING_PHASE = 4
SETTLE_S = 0.25  # the rig's default crossfade (0.2 s) and a margin
MIN_SYNC_S = 0.02
PEAK_WINDOW_SAMPLES = 5  # the peak sync force of the comparison: the largest 5 ms mean (1 kHz records)
ARRIVAL_S = 0.010  # the knob's impact at the blocker, left out of the peak on both sides (spikes seen: 1-4 ms)
MISSED_AT_ARRIVAL = "missed_period_at_arrival"  # why a synchronization is left out: a key of `left_out_syncs`
TELEMETRY_LOST = "telemetry_lost"  # ... and the other reason


def activation_index(records: np.ndarray, kind: str) -> int | None:
    """Index of the first record rendered by a model of `kind` (NaN `sleeve_m` = behavioural), or None."""
    physical = np.isfinite(records["sleeve_m"])
    hit = np.flatnonzero(physical if REGISTRY[kind].physical_design else ~physical)
    return int(hit[0]) if len(hit) else None


@dataclass(frozen=True)
class Replay:
    """The model run on a recorded knob trace: (n,) knob force along x (N) and phase per record."""

    knob_force_x_N: np.ndarray
    phase: np.ndarray


def replay(renderer, profile: Profile, records: np.ndarray, bandwidth_Hz: float | None = None) -> Replay:
    """Run `renderer` (a `physics.render.Renderer` of the profile's kind) on the recorded lever (`replay_ticks`)
    and add the knob's inertia: the knob mass the drive renders times the recorded acceleration; then pass the
    knob force through the drive's force loop (`drive_force_filter`; `bandwidth_Hz` None: the virtual drive's)."""
    packed = renderer.pack(profile)
    lever = np.column_stack([records["x_m"], records["y_m"], records["vx_m_s"], records["vy_m_s"]])
    force, phase = replay_ticks(renderer, packed, lever, records["model_ticks"])
    acceleration = np.gradient(records["vx_m_s"], records["time_s"]) if len(records) > 1 else np.zeros(1)
    knob = force + renderer.knob_mass(packed) * acceleration
    bandwidth = virtual_drive_bandwidth_Hz() if bandwidth_Hz is None else bandwidth_Hz
    return Replay(drive_force_filter(knob, records["time_s"], bandwidth), phase)


def virtual_drive_bandwidth_Hz() -> float:
    """The force bandwidth of the virtual drive the demo runs (`AxisPlant.bandwidth_Hz`, Hz)."""
    from runtime import AxisPlant  # the demo's drive model; a data class, no process started

    return float(AxisPlant().bandwidth_Hz)


def drive_force_filter(
    force: np.ndarray, t: np.ndarray, bandwidth_Hz: float, hold_s: float = LOAD_CELL_PERIOD_S
) -> np.ndarray:
    """(n,) force (N) at times `t` (s) as the drive's force loop passes it: first order with the time constant
    of the motor's bandwidth plus the mean delay of the load cell's sample-and-hold (`hold_s` / 2); exact for
    any step (the discrete first order of each interval), unit gain, so an impulse is kept."""
    tau = 1.0 / (2.0 * np.pi * bandwidth_Hz) + 0.5 * hold_s
    out = np.empty(len(force))
    if not len(force):
        return out
    y = float(force[0])
    dt = np.diff(t, prepend=t[0])
    for k in range(len(force)):
        y += (1.0 - np.exp(-dt[k] / tau)) * (float(force[k]) - y)
        out[k] = y
    return out


def replay_ticks(renderer, packed: np.ndarray, lever: np.ndarray, model_ticks: np.ndarray) -> tuple[np.ndarray, ...]:
    """The mechanism's force along x (N) and the phase at each record (each (n,)), ticking `renderer` on the
    packed parameters from the model's initial state as the rig's loop did: `model_ticks` (n,) renderer ticks
    per record (0: the model was held, more: catch-up with the lever (n, 4) interpolated from the previous
    record). The force at a record is the force of the command its last tick renders (before the rig's safety
    layer), at the recorded state."""
    state = renderer.initial_state(packed)
    i_phase = renderer.signal_names.index("phase")
    force = np.empty(len(lever))
    phase = np.empty(len(lever))
    prev = lever[0]
    command = np.full((2, 5), np.nan)
    signals = np.full(len(renderer.signal_names), np.nan)
    for k in range(len(lever)):
        n = int(model_ticks[k]) if k else 1
        if n == 1:
            state, command, signals = renderer.tick(packed, state, lever[k])
        elif n > 1:
            step = (lever[k] - prev) / n
            for i in range(1, n + 1):
                state, command, signals = renderer.tick(packed, state, prev + step * i)
        force[k] = -command[0, 0]
        phase[k] = signals[i_phase]
        prev = lever[k]
    return force, phase


def blocking_metrics(t: np.ndarray, x: np.ndarray, force: np.ndarray, phase: np.ndarray) -> list[dict[str, float]]:
    """Per synchronization (a run of blocking-phase samples of at least `MIN_SYNC_S` that ends inside the
    trace and starts at least `SETTLE_S` after its start): its `start_s`, `end_s`, the record index of its
    start `start_index` and `REPORTED_METRICS` (the peak from `ARRIVAL_S` after the start). Arrays (n,), SI."""
    blocking = np.rint(phase) == BLOCKING_PHASE
    edges = np.diff(np.concatenate([[0], blocking.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    dt = np.diff(t, append=t[-1])
    out = []
    for a, b in zip(starts, ends, strict=True):
        if b >= len(t) or t[a] - t[0] < SETTLE_S or t[b] - t[a] < MIN_SYNC_S:
            continue
        towards = np.sign(np.mean(x[a:b]))
        f = force[a:b] * towards
        impulse, duration = float(np.sum(f * dt[a:b])), float(t[b] - t[a])
        arrived = int(np.searchsorted(t[a:b], t[a] + ARRIVAL_S - 1e-9))  # first record ARRIVAL_S on
        out.append(
            {
                "start_s": float(t[a]),
                "end_s": float(t[b]),
                "start_index": int(a),
                "sync_impulse_Ns": impulse,
                "sync_time_s": duration,
                "mean_sync_force_N": impulse / duration,
                "peak_sync_force_N": windowed_peak(f[arrived:], PEAK_WINDOW_SAMPLES),
            }
        )
    return out


def missed_periods(records: np.ndarray, period_s: float) -> np.ndarray:
    """(n,) bool: the loop missed a period just before this record (its deadline, `time_s` less `lateness_us`,
    more than one `period_s` after the previous record's) or ran other than one model tick in it."""
    deadline = records["time_s"] - 1e-6 * records["lateness_us"].astype(np.float64)
    elapsed = np.rint(np.diff(deadline, prepend=deadline[:1] - period_s) / period_s)
    return (elapsed > 1) | (records["model_ticks"] != 1)


def missed_at_arrival(t: np.ndarray, missed: np.ndarray, start_index: int) -> bool:
    """Whether a missed period (`missed_periods`, (n,)) falls into a synchronization's arrival: from
    `PEAK_WINDOW_SAMPLES` records before its first blocking record `start_index` to `ARRIVAL_S` after it (the
    first record at or past that time included: its flag is about the time before it)."""
    lo = max(start_index - PEAK_WINDOW_SAMPLES, 0)
    hi = int(np.searchsorted(t, t[start_index] + ARRIVAL_S - 1e-9))
    return bool(np.any(missed[lo : hi + 1]))


def windowed_peak(force: np.ndarray, window: int) -> float:
    """The largest mean of `window` consecutive samples of (n,) `force` (N; all of them when n < window)."""
    if len(force) <= window:
        return float(np.mean(force))
    c = np.cumsum(np.concatenate([[0.0], force]))
    return float(np.max((c[window:] - c[:-window]) / window))


def rig_blocking_metrics(records: np.ndarray) -> list[dict[str, float]]:
    """`blocking_metrics` of the rig's side of telemetry records: the load cell on the rig's own phase signal."""
    return blocking_metrics(records["time_s"], records["x_m"], records["load_x_N"], records["phase"].astype(np.float64))


def first_lost_index(records: np.ndarray) -> int:
    """Index of the first record that follows a lost one (a gap in `seq`), or len(records) when none was lost."""
    gaps = np.flatnonzero(np.diff(records["seq"].astype(np.int64)) != 1)
    return int(gaps[0]) + 1 if len(gaps) else len(records)


def turn_start(records: np.ndarray, kind: str) -> tuple[int | None, bool]:
    """The first record of a turn's profile (`activation_index`) and whether records were lost just before it
    (then the true first tick may be among them and the replay cannot start where the rig's model did)."""
    start = activation_index(records, kind)
    lost = start is not None and start > 0 and int(records["seq"][start]) != int(records["seq"][start - 1]) + 1
    return start, lost


def rig_synchronizations(records: np.ndarray, kind: str, period_s: float) -> int:
    """Synchronizations the comparison keeps in a turn's telemetry (`wire.TELEMETRY_DTYPE`, from the push on,
    records every `period_s`), as `compare` counts them: from the first tick of the profile's kind, those
    before the first lost record and without a missed period at their arrival (`missed_at_arrival`)."""
    start, lost_before = turn_start(records, kind)
    if start is None or lost_before:
        return 0
    turn = records[start:]
    missed = missed_periods(turn, period_s)
    t = turn["time_s"]
    lost = first_lost_index(turn)
    lost_at = float(t[lost]) if lost < len(turn) else np.inf
    return sum(
        not missed_at_arrival(t, missed, e["start_index"]) and e["end_s"] < lost_at for e in rig_blocking_metrics(turn)
    )


def pair(rig: list[dict[str, float]], offline: list[dict[str, float]]) -> list[tuple[dict, dict]]:
    """Rig and offline synchronizations whose blocking intervals overlap, in time order (each used once)."""
    pairs, used = [], set()
    for a in rig:
        for j, b in enumerate(offline):
            if j not in used and a["start_s"] < b["end_s"] and b["start_s"] < a["end_s"]:
                pairs.append((a, b))
                used.add(j)
                break
    return pairs


def mean_metrics(episodes: list[dict[str, float]]) -> dict[str, float | None]:
    """Mean of each reported metric over synchronizations (None without one), plus their count `syncs`."""
    out = {k: float(np.mean([e[k] for e in episodes])) if episodes else None for k in REPORTED_METRICS}
    out["syncs"] = len(episodes)
    return out


def rel_errors(rig: dict[str, float | None], offline: dict[str, float | None]) -> dict[str, float | None]:
    """|rig - offline| / |offline| of every reported metric (None where a side has none or offline is 0)."""
    out: dict[str, float | None] = {}
    for k in REPORTED_METRICS:
        a, b = rig.get(k), offline.get(k)
        out[k] = None if a is None or b is None or b == 0.0 else round(abs(a - b) / abs(b), 5)
    return out


def max_rel_error(rig: dict[str, float | None], offline: dict[str, float | None]) -> float | None:
    """Largest |rig - offline| / |offline| over `COMPARED_METRICS` (None when a side had no synchronization)."""
    errors = []
    for k in COMPARED_METRICS:
        a, b = rig[k], offline[k]
        if a is None or b is None or b == 0.0:
            return None
        errors.append(abs(a - b) / abs(b))
    return float(max(errors))


def compare(renderer, profile: Profile, records: np.ndarray, lost_before: bool = False) -> dict[str, object]:
    """Rig metrics (load cell, rig phase) and offline metrics (replay), averaged over the paired
    synchronizations of one profile's turn, with the count of unpaired ones on either side.

    `records`: the turn's telemetry (`wire.TELEMETRY_DTYPE`) from the profile's first tick on, one record per
    tick of `renderer.tick_s`; `lost_before`: records were lost just before the first (`turn_start`).
    """
    rep = replay(renderer, profile, records)
    return compare_forces(records, rep.knob_force_x_N, rep.phase, renderer.tick_s, lost_before)


def compare_forces(
    records: np.ndarray,
    offline_force_N: np.ndarray,
    offline_phase: np.ndarray,
    period_s: float,
    lost_before: bool = False,
) -> dict[str, object]:
    """`compare` once the offline side is known: (n,) offline knob force (N) and phase per record of `records`
    (a turn's telemetry, one record per `period_s`). The pairs are averaged but those left out and counted
    (`left_out_syncs`): a missed period at the arrival (`missed_at_arrival`, either side's start), or a
    synchronization that ends after the first lost record (`first_lost_index`; all of them when `lost_before`):
    the replay skips the lost ticks the rig's model ran, so its state differs from there on."""
    t = records["time_s"]
    on_rig = rig_blocking_metrics(records)
    offline = blocking_metrics(t, records["x_m"], offline_force_N, offline_phase)
    missed = missed_periods(records, period_s)
    lost = 0 if lost_before else first_lost_index(records)
    lost_at = float(t[lost]) if lost < len(t) else np.inf
    pairs = pair(on_rig, offline)
    replayed = [(a, b) for a, b in pairs if max(a["end_s"], b["end_s"]) < lost_at]
    kept = [
        (a, b)
        for a, b in replayed
        if not (missed_at_arrival(t, missed, a["start_index"]) or missed_at_arrival(t, missed, b["start_index"]))
    ]
    n_lost = len(pairs) - len(replayed)
    rig_m = mean_metrics([a for a, _ in kept])
    off_m = mean_metrics([b for _, b in kept])
    err = max_rel_error(rig_m, off_m)
    return {
        "rig_metrics": _rounded(rig_m),
        "offline_metrics": _rounded(off_m),
        "rel_error": rel_errors(rig_m, off_m),
        "unpaired": {  # after the first lost record the two sides differ by construction: not counted there
            "rig": sum(bool(e["end_s"] < lost_at) for e in on_rig) - len(replayed),
            "offline": sum(bool(e["end_s"] < lost_at) for e in offline) - len(replayed),
        },
        "left_out_syncs": {MISSED_AT_ARRIVAL: len(replayed) - len(kept), TELEMETRY_LOST: n_lost},
        "max_rel_error": None if err is None else round(err, 5),
    }


def compare_turns(turns: list[tuple[Profile, float, float]], records: np.ndarray, renderers: dict) -> list[dict]:
    """One comparison (`compare`) per turn of a presentation, in the demo's summary form.

    `turns`: (profile, monotonic time of its push in s, time to its ack in s), in order; a turn's telemetry is
    what `records` holds from its push to the next one, while the rig runs. `renderers`: kind -> the offline
    `physics.render.Renderer`. A turn in which the profile's first tick is not found has empty metrics.
    """
    running = RIG_STATES.index("RUNNING")
    out = []
    for i, (profile, sent, ack_s) in enumerate(turns):
        stop = turns[i + 1][1] if i + 1 < len(turns) else np.inf
        after = records[(records["time_s"] >= sent) & (records["time_s"] < stop)]
        stopped = np.flatnonzero(after["state"] != running)  # the rig's shutdown ends the last turn
        after = after[: stopped[0]] if len(stopped) else after
        start, lost_before = turn_start(after, profile.kind)
        entry = {"name": profile.id, "kind": profile.kind, "acknowledged": True, "ack_ms": round(ack_s * 1e3, 2)}
        if start is None:
            entry.update({"rig_metrics": {}, "offline_metrics": {}, "max_rel_error": None})
        else:
            entry.update(compare(renderers[profile.kind], profile, after[start:], lost_before))
            entry["activation_ms"] = round((float(after["time_s"][start]) - sent) * 1e3, 2)
        out.append(entry)
    return out


def explanation(bandwidth_Hz: float | None = None) -> dict[str, object]:
    """What the two sides of the comparison are and which metrics its error covers: `text` (lines) and fields."""
    bandwidth = virtual_drive_bandwidth_Hz() if bandwidth_Hz is None else bandwidth_Hz
    tau_ms = 1e3 * (1.0 / (2.0 * np.pi * bandwidth) + 0.5 * LOAD_CELL_PERIOD_S)
    text = [
        "rig:        the load cell (the scripted hand's force on the knob) during the hand's shifts, per",
        "            synchronization (the blocking phase, from the rig's own phase signal)",
        "offline:    the same model run on the knob motion the rig recorded, tick by tick, its knob force",
        f"            passed through the drive's force loop (motor {bandwidth:g} Hz, load cell held 1 ms: first",
        f"            order, {tau_ms:.2f} ms) as the load cell sees it",
        "difference: |rig - offline| / offline per metric; the largest of the four is the profile's figure",
        f"peak:       the largest 5 ms mean from {ARRIVAL_S * 1e3:g} ms after the knob arrives at the blocker (its",
        "            impact, which the model samples at its ticks and the load cell does not feel, is left out)",
        f"left out:   {LEFT_OUT}",
        "            and, counted per profile, a synchronization in whose arrival the loop missed a period",
        "            and those after a lost telemetry record (the replay cannot run the ticks it lacks)",
    ]
    return {
        "rig": "load cell during the scripted hand's shifts",
        "offline": "model on the recorded knob motion, through the drive's force loop",
        "compared": list(COMPARED_METRICS),
        "left_out": LEFT_OUT,
        "drive_bandwidth_Hz": bandwidth,
        "drive_filter_tau_s": round(tau_ms * 1e-3, 6),
        "peak_after_arrival_s": ARRIVAL_S,
        "left_out_syncs": {
            MISSED_AT_ARRIVAL: "the loop missed a period while the knob arrived at the blocker",
            TELEMETRY_LOST: "it ended after a telemetry record was lost: the replay's model state differs from there",
        },
        "text": text,
    }


def _rounded(m: dict[str, float | None]) -> dict[str, float | None]:
    return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in m.items()}
