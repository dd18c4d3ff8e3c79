"""One browser client of the studio: its state, its panels, its background workers.

Every tab that connects gets a `ClientSession` with its own `EditorState`, its own GUI (`client.gui`,
`client.scene`) and its own workers, so two engineers on one studio never see each other's edits. GUI
callbacks run on viser's thread pool and only validate, record and hand off; simulations, comparisons,
pushes and fits run on workers and deliver results that are checked against the state (stale results
are dropped). `_ui_lock` serialises GUI rebuilds and result display between those threads.
"""

from __future__ import annotations

import html
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import viser

from physics.errors import ProfileError, UserError
from profiles import Profile, resolve_profile, stiff_features

from .fit_panel import FitPanel
from .panel_host import StudioHost
from .params_panel import ParamsPanel
from .plots import LivePlot, Overlay, ShiftPlots, message_html, ordered_metrics, table_html
from .profile_panel import ProfilePanel
from .rigs_panel import RigsPanel
from .scene import GateScene
from .simulate_panel import SimulatePanel
from .simulation import PATH_STEP_S, SimResult, SimSettings, run_simulation, shape_key
from .state import EditorState, Snapshot, flat_values
from .worker import LatestWorker

TICK_S = 1.0 / 30.0
"""Period of a session's animation tick (3D replay, live lever), s; plots and tables refresh every third."""


class ClientSession:
    """The studio as one browser client sees it. Built on connect, closed on disconnect."""

    def __init__(self, studio: StudioHost, client: viser.ClientHandle, profile: Profile, source: str):
        self.studio = studio
        self.client = client
        self.state = EditorState(profile, source)
        self._ui_lock = threading.RLock()
        self._closed = threading.Event()
        self._last_result: SimResult | None = None
        self._compare: tuple[Profile, str] | None = None
        self._compare_result: SimResult | None = None
        self._target: Overlay | None = None
        self._replay: tuple[np.ndarray, float, float] | None = None  # path, start (monotonic s), speed
        name = f"client-{client.client_id}"
        self._sim_worker: LatestWorker[Snapshot] = LatestWorker(
            f"{name}-simulate", self._simulate, self.internal_error, debounce_s=studio.debounce_s
        )
        self._compare_worker: LatestWorker[tuple[Profile, str, SimSettings]] = LatestWorker(
            f"{name}-compare", self._simulate_compare, self.internal_error
        )
        self._build()
        self._ticker = threading.Thread(target=self._tick_loop, name=f"{name}-tick", daemon=True)
        self._ticker.start()
        self.request_simulation(force=True)

    # ------------------------------------------------------------------ GUI

    def _build(self) -> None:
        gui = self.client.gui
        profile = self.state.profile
        with self._ui_lock, self.client.atomic():
            tabs = gui.add_tab_group()
            with tabs.add_tab("Profile"):
                self.profile_panel = ProfilePanel(self)
            params_tab = tabs.add_tab("Parameters")
            self.params_panel = ParamsPanel(self, params_tab)
            self.params_panel.rebuild(profile)
            with tabs.add_tab("Simulate"):
                self.simulate_panel = SimulatePanel(self)
            with tabs.add_tab("Fit"):
                self.fit_panel = FitPanel(self)
            with tabs.add_tab("Rigs"):
                self.rigs_panel = RigsPanel(self)
            panel = gui.add_panel()
            with panel.add_tab("Shift"):
                self.plots = ShiftPlots(gui, profile.kind)
            with panel.add_tab("Compare"):
                self.compare_html = gui.add_html(_placeholder("Pick a profile to compare in the Profile tab."))
            with panel.add_tab("Rig live"):
                self.live_plot = LivePlot(gui)
                self.live_html = gui.add_html(_placeholder("Turn on live telemetry in the Rigs tab."))
            panel.dock_right()
            panel.set_width(self.studio.plot_width)
            self.scene = GateScene(self.client.scene)
            self.scene.show_gate(profile)

    def notify(self, title: str, body: str, color: str = "blue", seconds: float | None = 6.0) -> None:
        self.client.add_notification(title, body, color=color, auto_close_seconds=seconds)

    def user_error(self, title: str, error: UserError) -> None:
        """Show a user's mistake: the validator's lines, each naming its field."""
        lines = [str(p) for p in error.problems] if isinstance(error, ProfileError) else [str(error)]
        body = "\n".join(lines[:6]) + (f"\n(and {len(lines) - 6} more)" if len(lines) > 6 else "")
        self.notify(title, body, color="red", seconds=10.0)

    def internal_error(self, error: BaseException) -> None:
        """Show an error of the studio itself (a background worker's failure), until closed."""
        self.notify(
            "Internal error", f"{type(error).__name__}: {error} (see the studio's log)", color="red", seconds=None
        )

    # ------------------------------------------------------------------ edits

    def edit(self, updates: Mapping[str, Any], source: object | None = None) -> bool:
        """Apply an edit; True when the validator accepted it. `source`: the control that made it (it shows the
        value already; every other control of the same names is brought up to date)."""
        try:
            profile = self.state.edit(updates)
        except ProfileError as e:
            self.params_panel.show_problems(message_html("sf-problems", "\n".join(str(p) for p in e.problems)))
            self.user_error("Edit refused", e)
            return False
        with self._ui_lock:
            self.params_panel.show_problems(self._stability_warning(profile))
            self.params_panel.refresh(profile, list(updates), skip=source)
            self.profile_panel.refresh()
            if any(n.startswith("gate.") for n in updates):
                self.scene.show_gate(profile)
        self.request_simulation()
        self.rigs_panel.profile_edited()
        return True

    def _stability_warning(self, profile: Profile) -> str | None:
        limit = float(profile.limits["limits.max_stiffness"])
        over = [
            f"{name}: puts {k:.4g} N/m at the knob, above limits.max_stiffness {limit:.4g} N/m (a rig refuses it)"
            for name, k in stiff_features(profile).items()
            if k > limit
        ]
        return message_html("sf-problems", "\n".join(over), color="#e67700") if over else None

    def open_profile(self, profile: Profile, source: str) -> None:
        """Work on `profile` from now on: rebuild the controls, the gate, the plots."""
        self.state.replace_profile(profile, source)
        with self._ui_lock, self.client.atomic():
            self.params_panel.rebuild(profile)
            self.params_panel.show_problems(self._stability_warning(profile))
            self.profile_panel.refresh()
            self.simulate_panel.profile_changed(profile)
            self.fit_panel.free_profile(profile)
            self.scene.show_gate(profile)
        self.request_simulation(force=True)
        self.rigs_panel.profile_edited()

    def accept_profile(self, profile: Profile, source: str) -> None:
        """Take over a profile of the same kind made from this one (a fit result) as an edit."""
        kind_changed = profile.kind != self.state.profile.kind
        if kind_changed:
            self.open_profile(profile, source)
            return
        self.state.replace_profile(profile, source, as_origin=False)
        with self._ui_lock:
            self.params_panel.refresh(profile)
            self.profile_panel.refresh()
        self.request_simulation(force=True)
        self.rigs_panel.profile_edited()

    # ------------------------------------------------------------------ simulation

    def request_simulation(self, force: bool = False) -> None:
        """Simulate the current state in the background (unless auto-refresh is off and not `force`)."""
        if force or self.simulate_panel.auto.value:
            snap = self.state.snapshot()
            if not self.studio.compile_gate.is_warm(shape_key(snap.profile, snap.settings)):
                self.simulate_panel.set_status("compiling the model for this shape (first run of it; seconds)...")
            else:
                self.simulate_panel.set_status("simulating...")
            self._sim_worker.submit(snap)
        if self._compare is not None:
            profile, label = self._compare
            self._compare_worker.submit((profile, label, self.state.settings))

    @property
    def simulating(self) -> bool:
        """A simulation of this client runs or waits."""
        return self._sim_worker.busy

    def _simulate(self, snap: Snapshot) -> None:
        try:
            result = run_simulation(snap.profile, snap.settings, self.studio.compile_gate)
        except UserError as e:
            self.simulate_panel.set_status(f"not simulated: {e}", error=True)
            self.user_error("Simulation refused", e)
            return
        with self._ui_lock, self.client.atomic():
            if self._closed.is_set() or not self.state.accept_result(snap.revision, snap.epoch):
                return
            self._last_result = result
            self._draw()
            what = "compiled and simulated" if result.compiled else "simulated"
            pending = " (newer edits pending)" if self._sim_worker.pending else ""
            self.simulate_panel.set_status(
                f"revision {snap.revision}: {what} {result.shift} in {result.seconds * 1e3:.0f} ms{pending}"
            )
        if self.simulate_panel.loop.value:
            self.replay()

    def _draw(self) -> None:
        """Draw the last result with its overlays, and the side-by-side tables when comparing."""
        result = self._last_result
        if result is None:
            return
        compare = self._compare_result if self._compare is not None else None
        label = self._compare[1] if self._compare is not None else ""
        self.plots.show(result, self.state.profile.kind, compare, self._target, compare_label=label)
        if self._compare is not None and compare is not None:
            self.compare_html.content = compare_html(self.state.profile, self._compare[0], label, result, compare)

    def last_result(self) -> SimResult | None:
        with self._ui_lock:
            return self._last_result

    # ------------------------------------------------------------------ compare and fit target overlays

    def set_compare(self, profile: Profile | None, label: str = "") -> None:
        """Compare with another profile (None: stop comparing)."""
        with self._ui_lock:
            self._compare = None if profile is None else (profile, label)
            self._compare_result = None
            if profile is None:
                self.compare_html.content = _placeholder("Pick a profile to compare in the Profile tab.")
                self._draw()
                return
            self.compare_html.content = _placeholder(f"simulating {html.escape(label)}...")
        self._compare_worker.submit((profile, label, self.state.settings))

    def _simulate_compare(self, job: tuple[Profile, str, SimSettings]) -> None:
        profile, label, settings = job
        try:
            result = run_simulation(profile, settings, self.studio.compile_gate)
        except UserError as e:
            self.user_error(f"Cannot simulate {label}", e)
            return
        with self._ui_lock, self.client.atomic():
            if self._closed.is_set() or self._compare is None or self._compare[0] is not profile:
                return
            self._compare_result = result
            self._draw()

    def set_target(self, overlay: Overlay | None) -> None:
        """Draw a fit target over the plots (None: remove it)."""
        with self._ui_lock:
            self._target = overlay
            self._draw()

    # ------------------------------------------------------------------ 3D

    def replay(self) -> None:
        """Animate the lever along the last simulated shift."""
        result = self.last_result()
        if result is None:
            return
        with self._ui_lock:
            self.scene.show_path(result.path_xy)
            self._replay = (result.path_xy, time.monotonic(), float(self.simulate_panel.speed.value))

    def _tick_loop(self) -> None:
        tick = 0
        while not self._closed.wait(TICK_S):
            tick += 1
            with self._ui_lock:
                if self._closed.is_set():
                    return
                self._animate()
                if tick % 3 == 0:
                    self.rigs_panel.tick()

    def _animate(self) -> None:
        live = self.rigs_panel.live_knob()
        if live is not None:
            self.scene.move_knob(*live)
            return
        if self._replay is None:
            return
        path, t0, speed = self._replay
        i = int((time.monotonic() - t0) * speed / PATH_STEP_S)
        if i >= len(path):  # the end of the shift: the knob stays in the new gear
            self._replay = None
            i = len(path) - 1
        self.scene.move_knob(float(path[i, 0]), float(path[i, 1]))

    # ------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        """Stop drawing: once this returns, no thread of the session sends the client anything."""
        with self._ui_lock:  # every drawing path checks `_closed` under this lock
            self._closed.set()
        self._sim_worker.close(0.0)
        self._compare_worker.close(0.0)
        self.fit_panel.close()
        self.rigs_panel.close()


def _placeholder(text: str) -> str:
    return f'<div style="font-size:0.85em;color:#868e96;padding:0.3em 0.5em">{text}</div>'


def compare_html(
    own: Profile, other: Profile, label: str, own_result: SimResult | None, other_result: SimResult | None
) -> str:
    """Side-by-side tables: the values that differ, and the metrics of both."""
    from author.display import DISPLAY

    from .layout import control_for, spec_of

    a, b = flat_values(own), flat_values(other)
    rows = []
    for name in sorted(set(a) | set(b)):
        va, vb = a.get(name), b.get(name)
        if va == vb:
            continue
        try:
            spec = spec_of(own.kind if name in a else other.kind, name)
            c = control_for(spec)
            unit, scale = c.unit, c.scale
        except KeyError:
            unit, scale = "", 1.0
        rows.append([html.escape(name), _shown(va, scale), _shown(vb, scale), html.escape(unit)])
    note = "" if own.kind == other.kind else f"kinds differ ({own.kind} and {other.kind}): parameters of one kind only"
    params = table_html(
        "sf-compare-params",
        ["value", html.escape(own.id), html.escape(label), "unit"],
        rows,
        title=f"Values that differ ({len(rows)})",
        note=note,
    )
    metric_rows = []
    if own_result is not None and other_result is not None:
        for key, value in ordered_metrics(own_result.metrics):
            text, unit, scale = DISPLAY.get(key, (key, "", 1.0))
            other_value = other_result.metrics.get(key, float("nan"))
            metric_rows.append([html.escape(text), _shown(value, scale), _shown(other_value, scale), html.escape(unit)])
    metrics = table_html(
        "sf-compare-metrics",
        ["metric", html.escape(own.id), html.escape(label), "unit"],
        metric_rows,
        title="Metrics side by side",
    )
    return metrics + params


def _shown(value: object, scale: float) -> str:
    if value is None:
        return "&mdash;"
    if isinstance(value, str):
        return html.escape(value)
    if isinstance(value, list):
        return html.escape(", ".join(f"{float(v) * scale:.4g}" for v in value))
    v = float(value)  # type: ignore[arg-type]
    return "&mdash;" if not np.isfinite(v) else f"{v * scale:.4g}"


def default_profile(name: str) -> tuple[Profile, str]:
    """The profile a new client starts with (a library name or a file) and where it came from."""
    from profiles import library_names

    return resolve_profile(name), (f"library {name}" if name in library_names() else f"file {name}")
