"""The shift-quality metrics in display terms: label, unit and scale of each, and how a value is printed."""

from __future__ import annotations

DISPLAY = {
    "peak_sync_force_N": ("peak sync force", "N", 1.0),
    "sync_time_s": ("sync time", "ms", 1e3),
    "sync_impulse_Ns": ("sync impulse", "N s", 1.0),
    "second_load_N": ("second load", "N", 1.0),
    "second_load_ratio": ("second load / sync peak", "", 1.0),
    "engage_peak_N": ("engagement peak force", "N", 1.0),
    "nibble_count": ("nibbles", "", 1.0),
    "clash": ("clash", "", 1.0),
    "clash_slip_rad_s": ("slip at engagement", "rpm", 60 / 6.283185307179586),
    "shift_time_s": ("shift time", "ms", 1e3),
    "knob_travel_m": ("knob travel", "mm", 1e3),
    "detent_out_peak_N": ("out-of-gear detent peak", "N", 1.0),
    "release_dip_N": ("release dip", "N", 1.0),
}
"""Metric name -> (label, display unit, factor from the SI value to the display unit)."""

COUNTS = ("nibble_count", "clash")  # counts (clash: 0 or 1 per shift); a mean over tooth phases is a fraction


def format_value(key: str, value: float) -> str:
    """A metric in display units: counts as integers (a mean of counts with two decimals), the rest to 0.001."""
    if key in COUNTS:
        return f"{value:.0f}" if float(value).is_integer() else f"{value:.2f}"
    return f"{value:.3f}"


def format_metrics(name: str, shift: str, metrics: dict, phases: int | None = None) -> str:
    """A metrics table in shift-quality terms and display units."""
    head = f"{name}, shift {shift}" + (f", mean over {phases} tooth phases" if phases else "")
    lines = [head, "-" * len(head)]
    for key, value in metrics.items():
        label, unit, scale = DISPLAY.get(key, (key, "", 1.0))
        lines.append(f"  {label:<26} {format_value(key, value * scale):>10} {unit}".rstrip())
    return "\n".join(lines)
