"""The Simulate tab: manoeuvre, shift, push force, duration, tooth phases; the 3D replay."""

from __future__ import annotations

from typing import TYPE_CHECKING

import viser

from physics.errors import UserError
from profiles import Profile

from .params_panel import shift_options
from .plots import message_html
from .simulation import MANEUVERS, MAX_PHASES

if TYPE_CHECKING:
    from .panel_host import PanelHost

OWN_SHIFT = "profile's shift"


class SimulatePanel:
    """Settings of one client's simulations and the replay controls, in the current GUI container."""

    def __init__(self, session: PanelHost):
        self._session = session
        gui = session.client.gui
        profile = session.state.profile
        settings = session.state.settings
        self.maneuver = gui.add_dropdown(
            "manoeuvre",
            MANEUVERS,
            initial_value=settings.maneuver,
            hint="robot: a shift robot pushing the knob through a spring; force: a knob force ramp",
        )
        self.shift = gui.add_dropdown(
            "shift",
            (OWN_SHIFT, *shift_options(profile)),
            hint="the shift to simulate (the profile's own unless chosen here)",
        )
        self.push = gui.add_slider(
            "push force [N]", 20.0, 300.0, 5.0, settings.push_force_N, hint="knob force of the force manoeuvre, N"
        )
        self.duration = gui.add_slider(
            "duration [s]", 0.2, 3.0, 0.1, settings.duration_s, hint="simulated time, s (at the profile's model step)"
        )
        self.phases = gui.add_slider(
            "tooth phases",
            0,
            MAX_PHASES,
            1,
            settings.phases,
            hint="Monte Carlo over N initial dog-tooth phases (0: one shift at the "
            "profile's phase); the table shows the mean and the spread",
        )
        self.auto = gui.add_checkbox(
            "simulate on every change", True, hint="re-simulate whenever a parameter or setting changes"
        )
        self.run = gui.add_button("Simulate now")
        self.status = gui.add_html(message_html("sf-sim-status", "waiting for the first simulation", "#868e96"))
        gui.add_divider()
        self.replay = gui.add_button("Replay in 3D", color="gray")
        self.speed = gui.add_slider("replay speed", 0.05, 1.0, 0.05, 0.25, hint="fraction of real time")
        self.loop = gui.add_checkbox(
            "replay after each simulation", False, hint="animate the 3D lever along every new simulated shift"
        )

        for handle, field, convert in (
            (self.maneuver, "maneuver", str),
            (self.push, "push_force_N", float),
            (self.duration, "duration_s", float),
            (self.phases, "phases", int),
        ):
            self._bind_setting(handle, field, convert)

        @self.shift.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                self._change(shift=None if self.shift.value == OWN_SHIFT else self.shift.value)

        @self.run.on_click
        def _(_: viser.GuiEvent) -> None:
            self._session.request_simulation(force=True)

        @self.replay.on_click
        def _(_: viser.GuiEvent) -> None:
            self._session.replay()

    def _bind_setting(self, handle, field: str, convert) -> None:
        @handle.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                self._change(**{field: convert(handle.value)})

    def _change(self, **changes: object) -> None:
        try:
            self._session.state.set_settings(**changes)
        except UserError as e:
            self._session.user_error("Setting refused", e)
            return
        self._session.request_simulation()

    def profile_changed(self, profile: Profile) -> None:
        """Offer the shifts of a new profile's gate."""
        options = (OWN_SHIFT, *shift_options(profile))
        if self.shift.value not in options:
            self._session.state.set_settings(shift=None)
        self.shift.options = options  # falls back to OWN_SHIFT when the chosen shift is gone

    def set_status(self, text: str, error: bool = False) -> None:
        """Show how the last simulation went, here and above the plots."""
        color = "#c92a2a" if error else "#495057"
        self.status.content = message_html("sf-sim-status", text, color)
        self._session.plots.status.content = message_html("sf-plot-status", text, color)
