"""The Fit tab: fit the current profile's free parameters to a target, and parameter sensitivities.

A target is a library profile (its simulated shift under the same manoeuvre) or an uploaded trace (CSV
with `time_s, knob_position_m, knob_force_N`, or MF4 with the channels named here). The fit is
`author.fit.run_fit` as `shiftfeel fit` runs it (`fit_worker`; a profile target's smooth metrics first, then the force
curves, Levenberg-Marquardt with forward-mode Jacobians; a trace target on a physical profile the population fit
with its screened basins), on its own thread: progress and the loss history show as it goes, Stop keeps the best
point of the runs so far, and the fitted profile is drawn as the
comparison until it is accepted (it becomes the working profile) or discarded. The sensitivity study gives
the elasticity of every smooth metric with respect to every fittable parameter; it runs on the same thread
slot (one long job per client), shows its progress, and Stop ends it between parameter chunks.
"""

from __future__ import annotations

import html
import tempfile
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import viser

from physics import MODEL_PARAMS
from physics.errors import UserError
from profiles import Profile, library_names, resolve_profile

from .fit_worker import FitJob, StopFit, fit_problem, run_fit_job, run_sensitivity, target_trace
from .layout import control_for
from .plots import Overlay, loss_plot, message_html, table_html
from .simulation import SimSettings

if TYPE_CHECKING:
    from .panel_host import PanelHost

UPLOADED = "uploaded trace"
MAX_TRACE_BYTES = 64 * 1024 * 1024
TRACE_SUFFIXES = (".csv", ".mf4", ".mdf")


class FitPanel:
    """One client's fit and studies, in the current GUI container."""

    def __init__(self, session: PanelHost):
        self._session = session
        self._gui = session.client.gui
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._uploaded = None  # the uploaded trace target
        self._result_values: dict[str, object] = {}
        self._free_boxes: dict[str, viser.GuiCheckboxHandle] = {}
        self._free_kind: str | None = None
        self._add_widgets(session)
        self._on_events()

    def _add_widgets(self, session: PanelHost) -> None:
        gui = self._gui
        names = library_names()
        gui.add_markdown(
            "Fit this profile's free parameters to a target; the Simulate tab's manoeuvre, shift, "
            "duration and tooth phases apply."
        )
        with gui.add_folder("Target"):
            self.target = gui.add_dropdown(
                "target",
                names,
                initial_value="crisp-sport" if "crisp-sport" in names else names[0],
                hint="a library profile, or the trace uploaded below",
            )
            self.upload = gui.add_upload_button("Target trace (.csv, .mf4)")
            self.channels = gui.add_text(
                "MF4 channels",
                "position=x_m,force=load_x_N",
                hint="ROLE=CHANNEL of an MF4 target (roles: position, force, input_speed, "
                "vehicle_speed); the rig recorder's names by default",
            )
        self._free_folder = gui.add_folder("Free parameters", expand_by_default=False)
        with self._free_folder:
            self.free_none = gui.add_button("Free none", color="gray")
            self.free_default = gui.add_button(
                "Free the default set",
                color="gray",
                hint="the parameters a knob force trace pins down best (author.fit)",
            )
        self.free_profile(session.state.profile)
        self.iterations = gui.add_slider("max iterations", 1, 100, 1, 30)
        self.run = gui.add_button("Run fit")
        self.stop = gui.add_button("Stop", color="gray", disabled=True)
        self.progress = gui.add_progress_bar(0.0, visible=False)
        self.status = gui.add_html(message_html("sf-fit-status", "no fit yet", "#868e96"))
        self.loss = loss_plot(gui)
        self.result = gui.add_html("")
        self.accept = gui.add_button("Accept fitted values", color="green", disabled=True)
        self.discard = gui.add_button("Discard", color="gray", disabled=True)
        with gui.add_folder("Sensitivity study", expand_by_default=False):
            self.study = gui.add_button(
                "Compute sensitivities",
                hint="d metric / d parameter by JAX for every fittable parameter, as "
                "elasticities (relative change of the metric per relative change)",
            )
            self.study_stop = gui.add_button("Stop study", color="gray", disabled=True)
            self.study_table = gui.add_html("")

    def _on_events(self) -> None:
        @self.free_none.on_click
        def _(_: viser.GuiEvent) -> None:
            for box in self._free_boxes.values():
                box.value = False

        @self.free_default.on_click
        def _(_: viser.GuiEvent) -> None:
            from author.fit import DEFAULT_FREE

            defaults = set(DEFAULT_FREE.get(self._free_kind or "", ()))
            for name, box in self._free_boxes.items():
                box.value = name in defaults

        @self.upload.on_upload
        def _(_: viser.GuiEvent) -> None:
            self._take_upload()

        @self.run.on_click
        def _(_: viser.GuiEvent) -> None:
            self._start_fit()

        @self.stop.on_click
        def _(_: viser.GuiEvent) -> None:
            self._stop.set()
            self._set_status("stopping after the current step...")

        @self.study_stop.on_click
        def _(_: viser.GuiEvent) -> None:
            self._stop.set()

        @self.accept.on_click
        def _(_: viser.GuiEvent) -> None:
            self._accept()

        @self.discard.on_click
        def _(_: viser.GuiEvent) -> None:
            self._clear_result()
            self._session.set_compare(None)

        @self.study.on_click
        def _(_: viser.GuiEvent) -> None:
            self._start_study()

    # ------------------------------------------------------------------ free parameters

    def free_profile(self, profile: Profile) -> None:
        """Offer the fittable parameters of `profile`'s kind, the documented default set ticked."""
        from author.fit import DEFAULT_FREE

        kind = profile.kind
        if kind == self._free_kind:
            return
        self._free_kind = kind
        for box in self._free_boxes.values():
            box.remove()
        self._free_boxes = {}
        defaults = set(DEFAULT_FREE.get(kind, ()))
        with self._free_folder:
            for spec in MODEL_PARAMS[kind]:
                if spec.fittable:
                    self._free_boxes[spec.name] = self._gui.add_checkbox(
                        spec.name, spec.name in defaults, hint=control_for(spec).hint
                    )

    def free_names(self) -> tuple[str, ...]:
        """The parameters ticked as free, in definition order."""
        return tuple(name for name, box in self._free_boxes.items() if box.value)

    # ------------------------------------------------------------------ targets

    def _take_upload(self) -> None:
        from author.fit.targets import Target, parse_channels, read_trace

        upload = self.upload.value
        suffix = Path(upload.name).suffix.lower()
        if suffix not in TRACE_SUFFIXES:
            self._session.notify(
                "Target refused", f"{upload.name}: a target trace ends in {', '.join(TRACE_SUFFIXES)}", color="red"
            )
            return
        if len(upload.content) > MAX_TRACE_BYTES:
            self._session.notify(
                "Target refused", f"{upload.name}: larger than {MAX_TRACE_BYTES >> 20} MiB", color="red"
            )
            return
        try:
            with tempfile.TemporaryDirectory() as folder:
                path = Path(folder) / Path(upload.name).name
                path.write_bytes(upload.content)
                trace = read_trace(str(path), parse_channels(self.channels.value) if suffix != ".csv" else None)
        except UserError as e:
            self._session.user_error(f"Cannot use {upload.name}", e)
            return
        self._uploaded = Target(upload.name, trace=trace)
        options = (*library_names(), f"{UPLOADED}: {upload.name}")
        self.target.options = options
        self.target.value = options[-1]
        self._session.set_target(Overlay.of_trace(upload.name, trace))
        self._session.notify(
            "Target", f"{upload.name}: {trace['time_s'].size} samples, {trace['time_s'][-1]:.3g} s", color="green"
        )

    def _chosen_target(self):
        from author.fit import Target

        value = self.target.value
        if value.startswith(f"{UPLOADED}: "):
            if self._uploaded is None:
                raise UserError("upload a target trace first")
            return self._uploaded
        return Target(value, profile=resolve_profile(value))

    # ------------------------------------------------------------------ fit

    def _start_fit(self) -> None:
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                self._session.notify("Fit", "a fit is running; stop it first", color="yellow")
                return
            try:
                job = FitJob(
                    self._session.state.profile,
                    self._chosen_target(),
                    self.free_names(),
                    self._session.state.settings,
                    int(self.iterations.value),
                )
            except UserError as e:
                self._session.user_error("Fit not started", e)
                return
            self._stop.clear()
            self._thread = threading.Thread(
                target=self._fit, args=(job,), daemon=True, name=f"client-{self._session.client.client_id}-fit"
            )
            self._thread.start()

    @property
    def running(self) -> bool:
        with self._lock:
            return self._thread is not None and self._thread.is_alive()

    def _fit(self, job: FitJob) -> None:
        self._clear_result()
        self.run.disabled = True
        self.stop.disabled = False
        self.progress.visible = True
        self.progress.animated = True
        self.progress.value = 0.0
        history: list[tuple[int, float]] = []
        t0 = time.perf_counter()
        last_draw = [0.0]

        def on_iteration(it: int, total: int, loss: float, damping: float) -> None:
            history.append((it, loss))
            now = time.perf_counter()
            if now - last_draw[0] > 0.2:
                last_draw[0] = now
                self._show_progress(it, total, loss, damping, history, now - t0)
            if self._stop.is_set():
                raise StopFit

        try:
            self._set_status(
                "setting up: simulating the target, compiling the shift and its Jacobian "
                "(first fit of a shape: tens of seconds)..."
            )
            problem, population = fit_problem(job)
            self._session.set_target(Overlay.of_trace(f"target {job.target.label}", target_trace(problem)))
            outcome = run_fit_job(job, problem, population, on_iteration)
        except UserError as e:
            self._set_status(f"fit failed: {e}", error=True)
            self._session.user_error("Fit failed", e)
            return
        finally:
            self.run.disabled = False
            self.stop.disabled = True
            self.progress.visible = False
        result, lm = outcome.result, outcome.result.lm
        if history:
            self._show_progress(history[-1][0], history[-1][0], lm.loss, 0.0, history, result.seconds)
        with self._lock:
            self._result_values = outcome.values
        self._set_status(
            f"{'stopped' if lm.interrupted else 'done'} ({lm.stop_reason}): loss {lm.initial_loss:.4g} -> "
            f"{lm.loss:.4g} N^2 in {lm.iterations} iterations, {result.simulations} shifts, {result.seconds:.1f} s "
            f"(search {result.search}: {result.runs} run{'s' if result.runs > 1 else ''})"
        )
        self.result.content = _result_html(outcome.analysis, job.start.kind, lm.initial_loss, lm.loss)
        self.accept.disabled = False
        self.discard.disabled = False
        self._session.set_compare(result.profile, "fitted")

    def _show_progress(self, it: int, total: int, loss: float, damping: float, history, seconds: float) -> None:
        with self._session.client.atomic():
            self.progress.animated = False
            self.progress.value = float(min(100.0, 100.0 * it / max(total, 1)))
            x = np.array([h[0] for h in history], np.float64)
            y = np.array([h[1] for h in history], np.float64)
            if x.size >= 1:
                finite = y[np.isfinite(y) & (y > 0)]
                lo, hi = (float(finite.min()) / 2.0, float(finite.max()) * 2.0) if finite.size else (0.1, 10.0)
                if x.size == 1:
                    x, y = np.concatenate([x - 1.0, x]), np.concatenate([y, y])
                self.loss.data = (x, y)
                self.loss.scales = {
                    "x": {"time": False, "auto": False, "range": (float(x[0]), float(x[-1]))},
                    "loss": {"distr": 3, "auto": False, "range": (lo, hi)},
                }
            self._set_status(f"iteration {it}/{total}: loss {loss:.4g} N^2 (damping {damping:.2g}), {seconds:.1f} s")

    def _set_status(self, text: str, error: bool = False) -> None:
        self.status.content = message_html("sf-fit-status", text, "#c92a2a" if error else "#495057")

    def _accept(self) -> None:
        """Take the fitted values into the working profile (an edit: changes made during the fit stay)."""
        with self._lock:
            values, self._result_values = self._result_values, {}
        if not values:
            return
        self._session.set_compare(None)
        if self._session.edit(values):
            self._clear_result()
            self._session.notify(
                "Fit accepted",
                f"{len(values)} fitted value(s) are now in the working profile: " + ", ".join(values),
                color="green",
            )

    def _clear_result(self) -> None:
        with self._lock:
            self._result_values = {}
        self.result.content = ""
        self.accept.disabled = True
        self.discard.disabled = True

    # ------------------------------------------------------------------ sensitivity

    def _start_study(self) -> None:
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                self._session.notify("Study", "a fit or study is running", color="yellow")
                return
            job = (self._session.state.profile, self._session.state.settings)
            self._stop.clear()
            self._thread = threading.Thread(
                target=self._sensitivity, args=job, daemon=True, name=f"client-{self._session.client.client_id}-study"
            )
            self._thread.start()

    def _sensitivity(self, profile: Profile, settings: SimSettings) -> None:
        self.study.disabled = True
        self.study_stop.disabled = False
        self.study_table.content = message_html(
            "sf-study-status",
            "computing (compiles the derivative of the whole shift first; tens of seconds)...",
            "#495057",
        )
        t0 = time.perf_counter()

        def on_chunk(done: int, total: int) -> None:
            if self._stop.is_set():
                raise StopFit
            self.study_table.content = message_html(
                "sf-study-status",
                f"{done / total:.0%} (the tangents, then their check against central differences), "
                f"{time.perf_counter() - t0:.1f} s...",
                "#495057",
            )

        try:
            result = run_sensitivity(profile, settings, on_chunk)
        except StopFit:
            self.study_table.content = message_html("sf-study-status", "study stopped", "#868e96")
            return
        except UserError as e:
            self.study_table.content = message_html("sf-study-status", f"not computed: {e}")
            return
        finally:
            self.study.disabled = False
            self.study_stop.disabled = True
        self.study_table.content = sensitivity_html(result, profile, time.perf_counter() - t0)

    def close(self) -> None:
        self._stop.set()


def _shown(value, spec) -> str:
    c = control_for(spec)
    if isinstance(value, list):
        return ", ".join(f"{v * c.scale:.4g}" for v in value)
    return f"{float(value) * c.scale:.4g}"


def _result_html(analysis, kind: str, initial_loss: float, final_loss: float) -> str:
    rows = []
    for p in analysis.params:
        spec = MODEL_PARAMS[kind][p.name]
        c = control_for(spec)
        stderr = p.stderr if not isinstance(p.stderr, list) else max(p.stderr)
        err = "not identified" if not np.isfinite(stderr) else f"&plusmn;{stderr * c.scale:.3g}"
        rows.append(
            [
                html.escape(p.name),
                _shown(p.start, spec),
                f"<b>{_shown(p.fitted, spec)}</b>",
                err,
                f"[{p.lower * c.scale:.4g}, {p.upper * c.scale:.4g}]",
                html.escape(c.unit),
            ]
        )
    notes = "<br>".join(html.escape(w) for w in (*analysis.warnings, *analysis.out_of_reach))
    return table_html(
        "sf-fit-result",
        ["parameter", "start", "fitted", "std. error", "range", "unit"],
        rows,
        title=f"Fitted values (loss {initial_loss:.4g} &rarr; {final_loss:.4g} N&sup2;)",
        note=notes,
    )


def sensitivity_html(result, profile: Profile, seconds: float, top: int = 4) -> str:
    shown = result.shown()
    status = result.status()
    rows = []
    for i, metric in enumerate(result.metrics):
        order = [j for j in np.argsort(-np.nan_to_num(np.abs(shown[i]), nan=-1.0)) if np.isfinite(shown[i, j])][:top]
        cells = (
            ", ".join(
                f"{html.escape(result.names[j])} {shown[i, j]:+.2f}" + ("" if status[i, j] == "tangent" else "&dagger;")
                for j in order
            )
            or "&mdash;"
        )
        for word, what in (("chaotic", "chaotic: not a number"), ("unchecked", "unchecked: not shown")):
            flagged = int(np.sum(status[i] == word))
            if flagged:
                cells += f" ({flagged} {what})"
        if np.all(status[i] == "no event"):
            cells = "no such event in this shift"
        rows.append([html.escape(metric), f"{result.values[i]:.4g}", cells])
    return table_html(
        "sf-sensitivity",
        ["metric", "value", f"largest elasticities (top {top})"],
        rows,
        title=f"Sensitivities of {html.escape(profile.id)} ({len(result.names)} parameters, {seconds:.1f} s)",
        note="elasticity: % change of the metric per % change of the parameter, checked against central "
        "differences; &dagger;: the central difference (the tangent is not stable there); chaotic: the "
        "differences at two steps disagree",
    )
