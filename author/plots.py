"""Figures of a simulated shift: the three panels of docs/references.md [2] figure 4 plus force over knob travel."""

from __future__ import annotations

from pathlib import Path

import numpy as np

PHASE_NAMES = {
    1: "leave gear",
    2: "neutral",
    3: "pre-sync",
    4: "blocking",
    5: "turn-back",
    6: "free fly",
    7: "engagement",
    8: "final travel",
}


def plot_shift(columns: dict[str, np.ndarray], path: str | Path, title: str, target: dict | None = None) -> None:
    """Write a PNG: speeds, knob force and sleeve position over time; knob force over knob travel.

    `target` (optional): columns of a target trace (time_s, knob_position_m, knob_force_N) to overlay.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_ms = columns["time_s"] * 1e3
    fig = plt.figure(figsize=(11, 8), constrained_layout=True)
    grid = fig.add_gridspec(3, 2, width_ratios=(3, 2))
    ax_speed = fig.add_subplot(grid[0, 0])
    ax_force = fig.add_subplot(grid[1, 0], sharex=ax_speed)
    ax_sleeve = fig.add_subplot(grid[2, 0], sharex=ax_speed)
    ax_travel = fig.add_subplot(grid[:, 1])
    rpm = 60.0 / (2.0 * np.pi)
    ax_speed.plot(t_ms, columns["gear_speed_rad_s"] * rpm, label="target idler gear")
    ax_speed.plot(t_ms, columns["hub_speed_rad_s"] * rpm, label="hub (output shaft)")
    if "countershaft_speed_rad_s" in columns:
        ax_speed.plot(t_ms, columns["countershaft_speed_rad_s"] * rpm, label="countershaft", alpha=0.6)
    ax_speed.set_ylabel("speed [rpm]")
    ax_speed.legend(loc="best", fontsize=8)
    ax_force.plot(t_ms, columns["knob_force_N"], label="knob force", color="C3")
    if target is not None:
        ax_force.plot(target["time_s"] * 1e3, target["knob_force_N"], "--", color="k", label="target")
    ax_force.set_ylabel("knob force [N]")
    ax_sleeve.plot(t_ms, columns["sleeve_position_m"] * 1e3, color="C2")
    ax_sleeve.set_ylabel("sleeve position [mm]")
    ax_sleeve.set_xlabel("time [ms]")
    phase = columns.get("phase")
    if phase is not None:
        _shade_phases(ax_force, t_ms, phase)
    ax_force.legend(loc="best", fontsize=8)
    ax_travel.plot(columns["knob_position_m"] * 1e3, columns["knob_force_N"], color="C3")
    if target is not None:
        ax_travel.plot(target["knob_position_m"] * 1e3, target["knob_force_N"], "--", color="k")
    ax_travel.set_xlabel("knob travel [mm]")
    ax_travel.set_ylabel("knob force [N]")
    ax_travel.set_title("force over travel")
    for ax in (ax_speed, ax_force, ax_sleeve, ax_travel):
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


SHADED = {4: ("C0", "blocking (synchronizing)"), 7: ("C1", "engagement (dog teeth)")}


def _shade_phases(ax, t_ms, phase) -> None:
    """Shade the blocking and engagement phases, each labelled once for the legend."""
    edges = np.flatnonzero(np.diff(phase) != 0) + 1
    starts = np.concatenate([[0], edges])
    ends = np.concatenate([edges, [len(phase) - 1]])
    labelled = set()
    for s, e in zip(starts, ends, strict=True):
        p = int(phase[s])
        if p in SHADED:
            color, label = SHADED[p]
            ax.axvspan(t_ms[s], t_ms[e], color=color, alpha=0.12, lw=0, label=None if p in labelled else label)
            labelled.add(p)
