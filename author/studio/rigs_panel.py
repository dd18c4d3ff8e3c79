"""The Rigs tab: online rigs, push with the rig's answer, live parameter tweaks, live telemetry, e-stop, reset.

Network calls run on workers (push, tweaks) or their own thread (e-stop, reset), never in a GUI callback. The
e-stop is sent first and confirmed after: `RigClient.estop` puts the stop at once, then waits for FAULT.
"""

from __future__ import annotations

import html
import threading
from typing import TYPE_CHECKING

import numpy as np
import viser

from author.rig_client import PushResult
from physics.errors import UserError
from profiles import Profile, wire

from .plots import message_html, table_html
from .worker import LatestWorker

if TYPE_CHECKING:
    from .panel_host import PanelHost

ALL_RIGS = "*"
NO_RIG = "(no rig online)"
TIMEOUT_S = 2.0


class RigsPanel:
    """One client's view of the rigs, in the current GUI container."""

    def __init__(self, session: PanelHost):
        self._session = session
        self._link = session.studio.link
        self._seen_version = -1
        gui = session.client.gui
        if self._link is None:
            gui.add_html(message_html("sf-rigs-off", f"No Zenoh session: {session.studio.link_error}", "#e67700"))
        self.table = gui.add_html(message_html("sf-rigs", "looking for rigs...", "#868e96"))
        self.rig = gui.add_dropdown(
            "rig", (NO_RIG,), hint="the rig to push to, tweak, watch and stop ('*': every online rig)"
        )
        self.push = gui.add_button(
            "Push this profile", hint="validate here, send over Zenoh; the rig answers with an ack or a reason"
        )
        self.live = gui.add_checkbox(
            "live parameter tweaks",
            False,
            hint="after a push, send every edit to the rig at once (it crossfades while the lever is held)",
        )
        self.watch = gui.add_checkbox(
            "live telemetry (plots and 3D)", False, hint="plot the rig's lever and forces and move the 3D lever with it"
        )
        self.estop = gui.add_button(
            "E-STOP", color="red", icon=viser.Icon.ALERT_OCTAGON, hint="stop the chosen rig now (every rig for '*')"
        )
        self.reset = gui.add_button(
            "Reset FAULT",
            icon=viser.Icon.REFRESH,
            hint="clear the chosen rig's latched FAULT once its cause is gone (it ramps in again); else it says why not",
        )
        self.replies = gui.add_html("")
        name = f"client-{session.client.client_id}"
        self._push_worker: LatestWorker[tuple[str, Profile]] = LatestWorker(
            f"{name}-push", self._do_push, session.internal_error
        )
        self._tweak_worker: LatestWorker[str] = LatestWorker(
            f"{name}-tweak", self._do_tweak, session.internal_error, debounce_s=0.05
        )

        @self.push.on_click
        def _(_: viser.GuiEvent) -> None:
            rig = self._chosen()
            if rig is not None:
                self._push_worker.submit((rig, self._session.state.profile))

        @self.estop.on_click
        def _(_: viser.GuiEvent) -> None:
            rig = self._chosen()
            if rig is not None:
                threading.Thread(target=self._do_estop, args=(rig,), name=f"{name}-estop", daemon=True).start()

        @self.reset.on_click
        def _(_: viser.GuiEvent) -> None:
            rig = self._chosen()
            if rig is not None:
                threading.Thread(target=self._do_reset, args=(rig,), name=f"{name}-reset", daemon=True).start()

        @self.live.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None and self.live.value:
                updates, target = self._session.state.rig_updates()
                if target is None:
                    self._session.notify(
                        "Live tweaks", "push the profile first: tweaks change what the rig renders", color="yellow"
                    )
                elif updates:
                    self.profile_edited()

    def _chosen(self) -> str | None:
        rig = self.rig.value
        if self._link is None or rig == NO_RIG:
            self._session.notify(
                "No rig", "no rig is online" + (self._link.unreachable_hint() if self._link else ""), color="yellow"
            )
            return None
        return rig

    # ------------------------------------------------------------------ push and tweaks

    def _do_push(self, job: tuple[str, Profile]) -> None:
        rig, profile = job
        assert self._link is not None
        try:
            result = self._link.client.push(profile, rig, TIMEOUT_S)
        except UserError as e:
            self._session.user_error("Push failed", e)
            return
        self._report("push", result, profile)

    def profile_edited(self) -> None:
        """The profile changed: send the change to the rig when live tweaks are on."""
        rig = self.rig.value
        if self._link is not None and self.live.value and rig != NO_RIG:
            self._tweak_worker.submit(rig)

    def _do_tweak(self, rig: str) -> None:
        assert self._link is not None
        updates, target = self._session.state.rig_updates()
        if target is None or not updates:
            return
        try:
            if len(updates) > wire.MAX_PARAMS:
                result = self._link.client.push(target, rig, TIMEOUT_S)
            else:
                result = self._link.client.set_params(rig, updates, TIMEOUT_S)
        except UserError as e:
            self._session.user_error("Tweak not sent", e)
            return
        self._report("tweak", result, target, quiet_acks=True)

    def _report(self, what: str, result: PushResult, profile: Profile, quiet_acks: bool = False) -> None:
        lines = []
        for reply in result.replies:
            if reply.ok:
                in_sync = reply.hash == profile.content_hash
                if in_sync:
                    self._session.state.rig_pushed(profile)
                text = str(reply) + ("" if in_sync else " (not this profile's hash: the rig had another profile)")
                lines.append(("ok", text))
                if not quiet_acks or not in_sync:
                    self._session.notify(f"Rig {reply.rig} accepted", text, color="green" if in_sync else "yellow")
            else:
                lines.append(("err", str(reply)))
                self._session.notify(f"Rig {reply.rig} rejected", reply.reason, color="red", seconds=12.0)
        for rig in result.silent:
            lines.append(("err", f"{rig}: no answer within {TIMEOUT_S:g} s"))
            self._session.notify(f"Rig {rig} did not answer", f"no answer within {TIMEOUT_S:g} s", color="yellow")
        if not result.replies and not result.silent:
            hint = self._link.unreachable_hint() if self._link else ""
            lines.append(("err", f"no rig answered within {TIMEOUT_S:g} s{hint}"))
            self._session.notify("No rig answered", f"no rig answered within {TIMEOUT_S:g} s{hint}", color="yellow")
        items = "".join(
            f'<li class="sf-reply-{kind}" style="color:{"#2b8a3e" if kind == "ok" else "#c92a2a"}">'
            f"{html.escape(text)}</li>"
            for kind, text in lines
        )
        self.replies.content = (
            f'<div class="sf-rig-replies" style="font-size:0.8em">last {what}:'
            f'<ul style="margin:0.2em 0;padding-left:1.2em">{items}</ul></div>'
        )

    def _do_estop(self, rig: str) -> None:
        assert self._link is not None
        try:
            faults = self._link.client.estop(rig, "e-stop from the studio", timeout_s=1.0)
        except UserError as e:
            self._session.user_error("E-stop failed", e)
            return
        if not faults:
            self._session.notify("E-stop sent", "no rig online confirmed it", color="red", seconds=None)
        for r, status in faults.items():
            if status is None:
                self._session.notify("E-stop sent", f"{r}: no FAULT status within 1 s", color="red", seconds=None)
            else:
                self._session.notify("E-stop", f"{r} is in FAULT: {'; '.join(status.faults)}", color="red")

    def _do_reset(self, rig: str) -> None:
        assert self._link is not None
        try:
            result = self._link.client.reset(rig, TIMEOUT_S)
        except UserError as e:
            self._session.user_error("Reset failed", e)
            return
        for reply in result.replies:
            if reply.ok:
                self._session.notify("Reset", str(reply), color="green")
            else:
                self._session.notify(f"Rig {reply.rig} not reset", reply.reason, color="red", seconds=12.0)
        for r in result.silent:
            self._session.notify("Reset", f"{r}: no answer within {TIMEOUT_S:g} s", color="yellow")
        if not result.replies and not result.silent:
            self._session.notify("Reset", f"no rig answered within {TIMEOUT_S:g} s", color="yellow")

    # ------------------------------------------------------------------ periodic (the session's tick, 10 Hz)

    def tick(self) -> None:
        if self._link is None:
            return
        version = self._link.version
        if version != self._seen_version:
            self._seen_version = version
            with self._session.client.atomic():
                self._show_rigs()
        if self.watch.value:
            rig = self.rig.value
            if rig not in (NO_RIG, ALL_RIGS):
                records = self._link.telemetry(rig)
                self._session.live_plot.show(records)
                self._session.live_html.content = _live_text(rig, records)

    def live_knob(self) -> tuple[float, float] | None:
        """The watched rig's latest lever position (x, y) in m, or None."""
        if self._link is None or not self.watch.value or self.rig.value in (NO_RIG, ALL_RIGS):
            return None
        records = self._link.telemetry(self.rig.value)
        if records.size == 0:
            return None
        return float(records["x_m"][-1]), float(records["y_m"][-1])

    def _show_rigs(self) -> None:
        assert self._link is not None
        rigs = self._link.rigs()
        own = self._session.state.profile.content_hash
        rows = []
        for rig, status in rigs:
            if status is None:
                rows.append([html.escape(rig), "?", "(no status yet)", ""])
                continue
            active = status.active
            if active is None:
                what = "-"
            else:
                mark = " &#10003; this profile" if active.hash == own else ""
                what = (
                    f'{html.escape(active.id)} <code class="sf-rig-hash" data-rig="{html.escape(rig)}">'
                    f"{active.hash[:12]}</code>{mark}"
                )
            rows.append([html.escape(rig), html.escape(status.state), what, html.escape("; ".join(status.faults))])
        hint = "" if rigs else f"no rig online{self._link.unreachable_hint()}"
        self.table.content = table_html(
            "sf-rigs", ["rig", "state", "profile", "faults"], rows, title="Online rigs", note=html.escape(hint)
        )
        options = tuple(r for r, _ in rigs)
        options = (*options, ALL_RIGS) if options else (NO_RIG,)
        if tuple(self.rig.options) != options:
            self.rig.options = options

    def close(self) -> None:
        self._push_worker.close(0.0)
        self._tweak_worker.close(0.0)


def _live_text(rig: str, records: np.ndarray) -> str:
    if records.size == 0:
        return message_html("sf-live", f"{rig}: no telemetry yet", "#868e96")
    last = records[-1]
    state = wire.RIG_STATES[int(last["state"])] if int(last["state"]) < len(wire.RIG_STATES) else "?"
    lost, _ = wire.count_lost(records["seq"])
    return message_html(
        "sf-live",
        f"{rig}: {state}, lever x {last['x_m'] * 1e3:.1f} mm y {last['y_m'] * 1e3:.1f} mm, force x "
        f"{last['force_x_N']:.1f} N, {records.size} records in the window, {lost} lost",
        "#495057",
    )
