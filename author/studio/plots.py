"""uPlot charts and HTML tables of the studio: docs/references.md [1] figure 12 and the shift-quality metrics.

- Knob force and knob position over time (figure 12, upper plot), with the compared profile and the fit
  target as dashed overlays.
- Idler gear and countershaft speeds over time (figure 12, lower plot).
- Knob force over knob travel: the feel as engineers draw it.
- The metrics table in shift-quality terms and display units (`author.display.DISPLAY`).
- Live rig telemetry, and the loss history of a fit.

uPlot draws every series against one x array; overlays sampled elsewhere are appended after the own
samples with NaN in the other series (NaN leaves a gap), so every scale gets an explicit range.
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import viser

from author.display import DISPLAY
from physics import REGISTRY

from .simulation import PLOT_POINTS, SimResult, decimate

RPM = 60.0 / (2.0 * math.pi)
OWN = "#1c7ed6"
COMPARE = "#868e96"
TARGET = "#f08c00"
POSITION = "#2f9e44"
SPEEDS = (
    ("gear_speed_rad_s", "idler gear (new)", "#e8590c"),
    ("other_gear_speed_rad_s", "idler gear (old)", "#ae3ec9"),
    ("countershaft_speed_rad_s", "countershaft", "#1c7ed6"),
    ("hub_speed_rad_s", "hub", "#2f9e44"),
)
BEHAVIOURAL_SPEEDS = (("slip_speed_rad_s", "virtual slip speed", "#e8590c"),)
TITLE_FORCE_TIME = "Knob force and position"
TITLE_SPEEDS = "Idler gear and countershaft speeds"
TITLE_TRAVEL = "Force over knob travel"


@dataclass(frozen=True)
class Overlay:
    """A second trace to draw over the own one: (n,) time (s), knob position (m), knob force (N)."""

    label: str
    time_s: np.ndarray
    knob_position_m: np.ndarray
    knob_force_N: np.ndarray

    @classmethod
    def of(cls, label: str, result: SimResult) -> Overlay:
        c = result.columns
        return cls(label, c["time_s"], c["knob_position_m"], c["knob_force_N"])

    @classmethod
    def of_trace(cls, label: str, columns: dict[str, np.ndarray]) -> Overlay:
        """From trace columns (`time_s`, `knob_position_m`, `knob_force_N`), thinned like a simulation."""
        keep = decimate(
            {k: columns[k] for k in ("time_s", "knob_position_m", "knob_force_N")}, "knob_force_N", PLOT_POINTS
        )
        return cls(label, keep["time_s"], keep["knob_position_m"], keep["knob_force_N"])


def value_range(*arrays: np.ndarray, pad: float = 0.06, floor: float = 1.0) -> tuple[float, float]:
    """(lo, hi) covering the finite values of `arrays` with `pad` of the span added, at least `floor` wide."""
    finite = [a[np.isfinite(a)] for a in arrays if a is not None and a.size]
    finite = [a for a in finite if a.size]
    if not finite:
        return (0.0, floor)
    lo = float(min(a.min() for a in finite))
    hi = float(max(a.max() for a in finite))
    span = max(hi - lo, floor)
    mid = 0.5 * (lo + hi)
    lo, hi = min(lo, mid - 0.5 * span), max(hi, mid + 0.5 * span)
    return (lo - pad * span, hi + pad * span)


def _axis(label: str, scale: str, side: int, grid: bool = True) -> viser.uplot.Axis:
    axis: viser.uplot.Axis = {"label": label, "scale": scale, "side": side}  # type: ignore[typeddict-item]
    if not grid:
        axis["grid"] = {"show": False}
    return axis


def _series(label: str, stroke: str, scale: str, dash: bool = False, width: float = 1.5) -> viser.uplot.Series:
    s: viser.uplot.Series = {"label": label, "stroke": stroke, "scale": scale, "width": width}
    if dash:
        s["dash"] = (6.0, 4.0)
    return s


def _resample(t_src: np.ndarray, y_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """`y_src(t_src)` on the times `t`; NaN outside the source's time span."""
    out = np.interp(t, t_src, y_src)
    out[(t < t_src[0]) | (t > t_src[-1])] = np.nan
    return out


class ShiftPlots:
    """The plots and the metrics table of one client, in the current GUI container."""

    def __init__(self, gui: viser.GuiApi, kind: str):
        empty = np.zeros(2)
        nan = np.full(2, np.nan)
        self.status = gui.add_html(message_html("sf-plot-status", "waiting for the first simulation", "#868e96"))
        self.force_time = gui.add_uplot(
            (np.array([0.0, 1000.0]), nan, nan, nan, nan),
            (
                {"label": "time [ms]"},
                _series("knob force [N]", OWN, "N", width=2.0),
                _series("compared [N]", COMPARE, "N", dash=True),
                _series("target [N]", TARGET, "N", dash=True),
                _series("knob position [mm]", POSITION, "mm"),
            ),
            title=TITLE_FORCE_TIME,
            scales={
                "x": {"time": False, "auto": False, "range": (0.0, 1000.0)},
                "N": {"auto": False, "range": (0, 1)},
                "mm": {"auto": False, "range": (-1, 1)},
            },
            axes=(_axis("time [ms]", "x", 2), _axis("force [N]", "N", 3), _axis("position [mm]", "mm", 1, grid=False)),
            aspect=2.0,
        )
        self.speeds = gui.add_uplot(
            (empty, nan),
            ({"label": "time [ms]"}, _series("speed [rpm]", OWN, "rpm")),
            title=TITLE_SPEEDS,
            scales={
                "x": {"time": False, "auto": False, "range": (0.0, 1000.0)},
                "rpm": {"auto": False, "range": (0, 1)},
            },
            axes=(_axis("time [ms]", "x", 2), _axis("speed [rpm]", "rpm", 3)),
            aspect=2.2,
        )
        self._speed_kind: str | None = None
        self.travel = gui.add_uplot(
            (empty, nan, nan, nan),
            (
                {"label": "knob travel [mm]"},
                _series("knob force [N]", OWN, "N", width=2.0),
                _series("compared [N]", COMPARE, "N", dash=True),
                _series("target [N]", TARGET, "N", dash=True),
            ),
            title=TITLE_TRAVEL,
            scales={"x": {"time": False, "auto": False, "range": (-1, 1)}, "N": {"auto": False, "range": (0, 1)}},
            axes=(_axis("knob travel [mm]", "x", 2), _axis("force [N]", "N", 3)),
            aspect=1.6,
        )
        self.metrics = gui.add_html(metrics_html(None))
        self._set_speed_series(kind)

    def _set_speed_series(self, kind: str) -> None:
        if kind == self._speed_kind:
            return
        self._speed_kind = kind
        chosen = SPEEDS if REGISTRY[kind].physical_design else BEHAVIOURAL_SPEEDS
        self.speeds.series = ({"label": "time [ms]"}, *(_series(label, color, "rpm") for _, label, color in chosen))
        self.speeds.data = (np.zeros(2), *(np.full(2, np.nan) for _ in chosen))

    def show(
        self,
        result: SimResult,
        kind: str,
        compare: SimResult | None,
        target: Overlay | None,
        compare_label: str = "",
    ) -> None:
        """Draw a result (with the overlays of a compared profile and a fit target)."""
        c = result.columns
        t = c["time_s"]
        t_ms = t * 1e3
        x_mm = c["knob_position_m"] * 1e3
        f = c["knob_force_N"]
        span_ms = (0.0, max(float(t_ms[-1]), 1.0))
        overlays = [Overlay.of(compare_label, compare) if compare is not None else None, target]
        on_t = [_resample(o.time_s, o.knob_force_N, t) if o is not None else np.full(t.shape, np.nan) for o in overlays]
        self.force_time.data = (t_ms, f, on_t[0], on_t[1], x_mm)
        self.force_time.scales = {
            "x": {"time": False, "auto": False, "range": span_ms},
            "N": {"auto": False, "range": value_range(f, *on_t, floor=10.0)},
            "mm": {"auto": False, "range": value_range(x_mm, floor=5.0)},
        }
        self._set_speed_series(kind)
        chosen = SPEEDS if REGISTRY[kind].physical_design else BEHAVIOURAL_SPEEDS
        speeds = [c[name] * RPM if name in c else np.full(t.shape, np.nan) for name, _, _ in chosen]
        self.speeds.data = (t_ms, *speeds)
        self.speeds.scales = {
            "x": {"time": False, "auto": False, "range": span_ms},
            "rpm": {"auto": False, "range": value_range(*speeds, floor=50.0)},
        }
        sources = [(f, x_mm), *((o.knob_force_N, o.knob_position_m * 1e3) if o is not None else None for o in overlays)]
        present = [(slot, src) for slot, src in enumerate(sources) if src is not None]
        x_all = np.concatenate([x for _, (_, x) in present])
        travel_cols = [np.full(x_all.size, np.nan) for _ in sources]
        offset = 0
        for slot, (force, x) in present:
            travel_cols[slot][offset : offset + x.size] = force
            offset += x.size
        self.travel.data = (x_all, *travel_cols)
        self.travel.scales = {
            "x": {"time": False, "auto": False, "range": value_range(x_all, pad=0.03, floor=5.0)},
            "N": {"auto": False, "range": value_range(*travel_cols, floor=10.0)},
        }
        self.metrics.content = metrics_html(result, compare, compare_label)


def _fmt(value: float, scale: float) -> str:
    if value is None or not math.isfinite(value):
        return "&mdash;"
    v = value * scale
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}" if abs(v) < 10 else f"{v:.1f}"


def ordered_metrics(metrics: dict[str, float]) -> list[tuple[str, float]]:
    """Metrics in the order of the shift-quality table (`DISPLAY`), any others after."""
    return [(k, metrics[k]) for k in DISPLAY if k in metrics] + [(k, v) for k, v in metrics.items() if k not in DISPLAY]


def metrics_html(result: SimResult | None, compare: SimResult | None = None, compare_label: str = "") -> str:
    """The metrics table (`<table class="sf-metrics">`, one `<tr data-metric=KEY>` per metric)."""
    if result is None:
        return '<div class="sf-metrics-empty" style="font-size:0.85em;color:#868e96">no simulation yet</div>'
    phases = result.phase_metrics
    head = ["metric", "value", "unit"]
    if compare is not None:
        head.append(html.escape(compare_label or "compared"))
    if phases is not None:
        head.append(f"min &ndash; max over {result.settings.phases} phases")
    rows = []
    for key, value in ordered_metrics(result.metrics):
        label, unit, scale = DISPLAY.get(key, (key, "", 1.0))
        cells = [html.escape(label), f'<b class="sf-value">{_fmt(value, scale)}</b>', html.escape(unit)]
        if compare is not None:
            cells.append(_fmt(compare.metrics.get(key, float("nan")), scale))
        if phases is not None and key in phases:
            v = phases[key]
            cells.append(f"{_fmt(float(np.min(v)), scale)} &ndash; {_fmt(float(np.max(v)), scale)}")
        rows.append(f'<tr data-metric="{key}">' + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    title = f"Metrics, shift {html.escape(result.shift)}, {html.escape(result.settings.maneuver)}" + (
        f", mean over {result.settings.phases} tooth phases" if phases is not None else ""
    )
    return (
        f'<div style="font-size:0.8em;padding:0 0.5em"><div style="font-weight:600;margin:0.3em 0">{title}</div>'
        '<table class="sf-metrics" style="border-collapse:collapse;width:100%">'
        + "<tr>"
        + "".join(f'<th style="text-align:left;border-bottom:1px solid #ccc">{h}</th>' for h in head)
        + "</tr>"
        + "".join(rows)
        + "</table></div>"
    )


def table_html(
    css_class: str, head: Sequence[str], rows: Sequence[Sequence[str]], title: str = "", note: str = ""
) -> str:
    """A small table (cells already escaped or plain text)."""
    th = "".join(f'<th style="text-align:left;border-bottom:1px solid #ccc;padding-right:0.6em">{h}</th>' for h in head)
    th = f"<tr>{th}</tr>" if head else ""
    body = "".join("<tr>" + "".join(f'<td style="padding-right:0.6em">{c}</td>' for c in r) + "</tr>" for r in rows)
    return (
        '<div style="font-size:0.8em;padding:0 0.5em">'
        + (f'<div style="font-weight:600;margin:0.3em 0">{title}</div>' if title else "")
        + f'<table class="{css_class}" style="border-collapse:collapse;width:100%">{th}{body}</table>'
        + (f'<div style="color:#868e96;margin-top:0.3em">{note}</div>' if note else "")
        + "</div>"
    )


def message_html(css_class: str, text: str, color: str = "#c92a2a") -> str:
    """One or more lines of text in a coloured box (`<div class=css_class>`)."""
    lines = "<br>".join(html.escape(line) for line in text.splitlines())
    return f'<div class="{css_class}" style="font-size:0.8em;color:{color};padding:0.2em 0.5em">{lines}</div>'


class LivePlot:
    """Rig telemetry over the last seconds: commanded force, load cell force, lever position (shift axis)."""

    WINDOW_S = 5.0

    def __init__(self, gui: viser.GuiApi):
        nan = np.full(2, np.nan)
        self.plot = gui.add_uplot(
            (np.array([-self.WINDOW_S, 0.0]), nan, nan, nan),
            (
                {"label": "time [s]"},
                _series("commanded force x [N]", OWN, "N", width=2.0),
                _series("load cell x [N]", TARGET, "N"),
                _series("lever x [mm]", POSITION, "mm"),
            ),
            title="Rig telemetry (shift axis)",
            scales={
                "x": {"time": False, "auto": False, "range": (-self.WINDOW_S, 0.0)},
                "N": {"auto": False, "range": (-10, 10)},
                "mm": {"auto": False, "range": (-60, 60)},
            },
            axes=(_axis("time [s]", "x", 2), _axis("force [N]", "N", 3), _axis("position [mm]", "mm", 1, grid=False)),
            aspect=2.0,
        )

    def show(self, records: np.ndarray) -> None:
        """Draw (n,) `wire.TELEMETRY_DTYPE` records, newest last (thinned to about 1000 rows)."""
        if records.size < 2:
            return
        step = max(1, records.size // 1000)
        r = records[::step]
        t = r["time_s"] - r["time_s"][-1]
        fx, load, x = r["force_x_N"], r["load_x_N"], r["x_m"] * 1e3
        self.plot.data = (t, fx, load, x)
        self.plot.scales = {
            "x": {"time": False, "auto": False, "range": (-self.WINDOW_S, 0.0)},
            "N": {"auto": False, "range": value_range(fx, load, floor=10.0)},
            "mm": {"auto": False, "range": value_range(x, floor=10.0)},
        }


def loss_plot(gui: viser.GuiApi) -> viser.GuiUplotHandle:
    """An empty loss-history chart (iteration, loss on a log scale)."""
    return gui.add_uplot(
        (np.array([0.0, 1.0]), np.array([1.0, 1.0])),
        ({"label": "iteration"}, _series("loss", OWN, "loss", width=2.0)),
        title="Fit: loss history",
        scales={"x": {"time": False, "auto": True}, "loss": {"distr": 3, "auto": True}},
        axes=(_axis("iteration", "x", 2), _axis("loss", "loss", 3)),
        aspect=2.4,
    )


def curve_preview(gui: viser.GuiApi, title: str, x_label: str, y_label: str) -> viser.GuiUplotHandle:
    """A small chart of one table: force over position at the knots."""
    return gui.add_uplot(
        (np.array([0.0, 1.0]), np.array([0.0, 0.0])),
        ({"label": x_label}, {**_series(y_label, OWN, "y", width=2.0), "points": {"show": True, "size": 5}}),
        title=title,
        scales={"x": {"time": False, "auto": False, "range": (0, 1)}, "y": {"auto": False, "range": (0, 1)}},
        axes=(_axis(x_label, "x", 2), _axis(y_label, "y", 3)),
        aspect=2.2,
    )


def show_curve(handle: viser.GuiUplotHandle, x: np.ndarray, y: np.ndarray) -> None:
    handle.data = (np.asarray(x, np.float64), np.asarray(y, np.float64))
    handle.scales = {
        "x": {"time": False, "auto": False, "range": value_range(x, pad=0.04, floor=1.0)},
        "y": {"auto": False, "range": value_range(y, floor=1.0)},
    }
