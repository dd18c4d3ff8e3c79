"""What the demo says: the rig's start-up stages in a user's words, and the summary of the presentation as text."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from author.demo_compare import REPORTED_METRICS

if TYPE_CHECKING:
    from profiles.wire import Status

_LOOP_STARTS = (
    "the rig's loop process starts and compiles its renderers (the first run on a machine compiles "
    "them, later runs load them from the compilation cache)"
)


def rig_stage(line: str) -> str | None:
    """A start-up stage the rig's log line stands for, in a user's words (None: not a stage)."""
    text = line.split(": ", 1)[1] if ": " in line else line
    if "socketcand hub on" in line:
        return "the rig's CAN hub is up (socketcand protocol on 127.0.0.1)"
    if line.startswith("INFO runtime.supervisor: rig settings"):
        return _LOOP_STARTS
    if "CAN bus open" in line:
        return "the rig's renderers are ready and its loop opened the CAN bus"
    if "virtual actuator process" in line:
        return "the virtual actuator is running (the simulated drive and the scripted hand)"
    if "rig state" in line:
        return "the rig: " + text.removeprefix("rig state ")
    if line.startswith(("WARNING", "ERROR", "error")):
        return "the rig says: " + text
    return None


WAITING = {  # what the rig does after each of its start-up stages
    "the rig's CAN hub is up (socketcand protocol on 127.0.0.1)": "the rig prepares its loop process",
    _LOOP_STARTS: "the rig's loop compiles its renderers (or loads them from the cache)",
    "the rig's renderers are ready and its loop opened the CAN bus": "the virtual actuator process starts",
    "the virtual actuator is running (the simulated drive and the scripted hand)": "the rig enables the drive",
}


def waiting_for(last: Status) -> str:
    """What the start-up waits for, given the rig's last status."""
    return f"the rig is in {last.state}, waiting to run"


def summary_text(s: dict) -> str:
    """The demo's summary (`DemoRun.run`) as text: the comparison explained, a table per profile, the rig's figures."""
    lines = ["", *s["comparison"]["text"], ""]
    for p in s["profiles"]:
        err = p["max_rel_error"]
        unpaired = p.get("unpaired", {})
        one_side = (
            f" (seen on one side only: {unpaired['rig']} on the rig, {unpaired['offline']} offline)"
            if unpaired.get("rig") or unpaired.get("offline")
            else ""
        )
        left = p.get("left_out_syncs", {})
        why = {
            "missed_period_at_arrival": "a missed period as the knob arrived at the blocker",
            "telemetry_lost": "after lost telemetry",
        }
        left_text = "".join(f"; {n} left out ({why.get(k, k)})" for k, n in left.items() if n)
        syncs = _count(p["rig_metrics"].get("syncs", 0), "synchronization")
        largest = "-" if err is None else f"{100 * err:.1f} %"
        lines.append(
            f"{p['name']} ({p['kind']}): push acknowledged in {p['ack_ms']:.0f} ms; "
            f"{syncs} compared{left_text}, largest difference {largest}{one_side}"
        )
        if err is None:
            lines.append(
                "  no synchronization completed in this turn (a slow hand on a busy machine): nothing to compare"
            )
            continue
        lines.append(f"  {'metric':<20} {'rig':>10} {'offline':>10} {'difference':>11}")
        for k in REPORTED_METRICS:
            rig, off = p["rig_metrics"].get(k), p["offline_metrics"].get(k)
            rel = p.get("rel_error", {}).get(k)
            lines.append(f"  {k:<20} {_num(rig):>10} {_num(off):>10} {_pct(rel):>11}")
    lines.append("")
    lines += rig_lines(s)
    return "\n".join(lines)


def rig_lines(s: dict) -> list[str]:
    """The rig's figures and what its missed deadlines mean for the comparison."""
    start = s.get("startup", {})
    fault = f" ({s['fault']})" if s["fault"] else ""
    running_s, first_ack_s = start.get("rig_running_s", float("nan")), start.get("first_ack_s", float("nan"))
    lines = [
        f"rig: {s['ticks']} ticks, {s['faults']} faults{fault}, telemetry lost {s['telemetry_lost']}; "
        f"RUNNING {running_s:.1f} s after the demo started, first push acknowledged at {first_ack_s:.1f} s"
    ]
    if (s.get("overtime_s") or 0.0) >= 0.1:
        lines.append(
            f"the presentation ran {s['overtime_s']:.1f} s over --seconds: a turn waited for its first synchronization"
        )
    if s.get("telemetry_lost"):
        lines.append(
            f"telemetry lost: {s['telemetry_lost']} records this process did not receive in time (a busy "
            "machine); a turn's synchronizations after its first lost record are left out of the comparison"
        )
    missed = s.get("missed_deadline_fraction")
    if missed is None:
        return lines
    text = f"missed deadlines: {s['overruns']} of the 1 ms periods ({100 * missed:.2f} %)"
    if missed == 0:
        return [*lines, text + "."]
    lines.append(text + ":")
    lines.append("  periods in which this machine did not run the rig's loop in time (other work on its CPUs). The")
    lines.append("  loop then advances the model by the elapsed periods in one tick and the offline replay does the")
    lines.append("  same, so the comparison stays like for like (a synchronization whose arrival at the blocker")
    lines.append("  a missed period touched is left out); the hand felt a coarser force in those periods.")
    if missed > 0.01:
        lines.append("  Above 1 % the feel is rough: a real rig wants a dedicated core (`shiftfeel rig --self-test`")
        lines.append("  says whether a machine holds the rate).")
    return lines


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _pct(v: object) -> str:
    return f"{100 * v:.1f} %" if isinstance(v, float) and math.isfinite(v) else "-"


def _num(v: object) -> str:
    return f"{v:.4g}" if isinstance(v, float) and math.isfinite(v) else "-"
