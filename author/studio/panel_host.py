"""What a studio tab's panel needs from its browser client's session (`PanelHost`), and what a session needs
from the studio server (`StudioHost`).

The panels (`*_panel.py`) are built by `ClientSession` (`session.py`) and talk back to it only through
`PanelHost`; the session sees the server (`app.Studio`) only through `StudioHost`. So the panels import nothing
of the session and the session nothing of the server: the imports go one way (app, session, panels, this).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

import viser

from physics.errors import UserError
from profiles import Profile

from .plots import LivePlot, Overlay, ShiftPlots
from .rigs import RigLink
from .simulation import CompileGate
from .state import EditorState


class StudioHost(Protocol):
    """The studio server as a session and its panels see it (`app.Studio` implements it)."""

    save_dir: Path
    """Where the Profile tab saves profiles."""
    debounce_s: float
    """Quiet time after an edit before the session simulates, s."""
    plot_width: float
    """Width of the plot panel (viser's units)."""
    compile_gate: CompileGate
    """Lets one session at a time compile (or load) a simulation."""
    link: RigLink | None
    """The Zenoh link to the rigs (None without one)."""
    link_error: str
    """Why there is no link ("" when there is one)."""


class PanelHost(Protocol):
    """The session as its panels see it (`ClientSession` implements it)."""

    client: viser.ClientHandle
    """The browser client the panels draw on."""
    state: EditorState
    """The profile being edited and the simulation settings."""
    studio: StudioHost
    """The studio server: its Zenoh link, save folder and settings."""
    plots: ShiftPlots
    live_plot: LivePlot
    live_html: Any
    """The Rig live tab's text (a viser HTML handle)."""

    def notify(self, title: str, body: str, color: str = "blue", seconds: float | None = 6.0) -> None:
        """A notification on the client; `seconds` None keeps it until closed."""

    def user_error(self, title: str, error: UserError) -> None:
        """Show a user's mistake, each line naming its field."""

    def internal_error(self, error: BaseException) -> None:
        """Show an error of the studio itself (a background worker's failure)."""

    def edit(self, updates: Mapping[str, Any], source: object | None = None) -> bool:
        """Apply an edit of values by dotted name; True when the validator accepted it."""

    def open_profile(self, profile: Profile, source: str) -> None:
        """Work on `profile` from now on."""

    def accept_profile(self, profile: Profile, source: str) -> None:
        """Take over a profile of the same kind made from this one (a fit result) as an edit."""

    def set_compare(self, profile: Profile | None, label: str = "") -> None:
        """Compare with another profile (None: stop comparing)."""

    def set_target(self, overlay: Overlay | None) -> None:
        """Draw a fit target over the plots (None: remove it)."""

    def request_simulation(self, force: bool = False) -> None:
        """Simulate the current state in the background."""

    def replay(self) -> None:
        """Animate the lever along the last simulated shift."""
