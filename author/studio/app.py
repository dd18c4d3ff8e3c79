"""The studio server: one viser server, one Zenoh link, one `ClientSession` per browser tab.

```python
studio = Studio(host="127.0.0.1", port=8080, zenoh=wire.zenoh_config(connect=["tcp/127.0.0.1:7447"]))
print(studio.url)          # the port really bound (a busy port becomes the next free one)
...
studio.close()
```
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from pathlib import Path

import viser
import zenoh

from physics.errors import UserError
from profiles import DEFAULT_PROFILE, wire

from . import page
from .rigs import RigLink
from .session import ClientSession, default_profile
from .simulation import CompileGate, WarmUp

log = logging.getLogger(__name__)

DEFAULT_WARM_UP: tuple[tuple[str, str], ...] = (
    (DEFAULT_PROFILE, "robot"),
    ("presentation-demo", "robot"),
    (DEFAULT_PROFILE, "force"),
)
"""Shapes compiled at start-up, in order: the default profile's robot shift (what a new client shows
first), then the behavioural kind, then the force manoeuvre."""


class Studio:
    """The authoring studio. Starts serving on construction; `close()` stops it.

    **Arguments:**

    - `host`, `port`: where to serve (loopback unless told otherwise; port 0 picks a free one).
    - `zenoh`: configuration of the studio's Zenoh session (None: no rigs).
    - `prefix`: key prefix of the rigs.
    - `start_profile`: library name or file every new client starts with.
    - `save_dir`: where "Save" writes `ID.json`.
    - `warm_up`: (library profile, manoeuvre) pairs compiled in the background at start.
    - `debounce_s`: quiet time a simulation waits for a newer edit before it starts. 0 (the default) starts
      at once: edits that arrive while a simulation runs are coalesced into the next one anyway, so a drag
      costs one simulation at a time; a positive value also skips the first values of a drag, and adds itself
      to every slider-to-plot time (`tests/benchmarks/ui.py`).
    - `plot_width`: width of the plot panel, px.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        zenoh_config: zenoh.Config | None = None,
        prefix: str = wire.DEFAULT_PREFIX,
        start_profile: str = DEFAULT_PROFILE,
        save_dir: str | Path = ".",
        warm_up: Sequence[tuple[str, str]] = DEFAULT_WARM_UP,
        debounce_s: float = 0.0,
        plot_width: int = 580,
    ):
        import physics.simulate  # noqa: F401  (JAX and the models: imported before the first client needs them)

        self.start_profile = start_profile
        default_profile(start_profile)  # a bad start profile fails here, before anything is served
        self.save_dir = Path(save_dir)
        if not self.save_dir.is_dir():
            raise UserError(f"save folder {save_dir}: no such directory")
        self.debounce_s = debounce_s
        self.plot_width = plot_width
        self.compile_gate = CompileGate()
        self.link: RigLink | None = None
        self.link_error = ""
        if zenoh_config is not None:
            try:
                self.link = RigLink.open(zenoh_config, prefix)
            except UserError as e:
                self.link_error = str(e)
                log.warning("studio runs without rigs: %s", e)
        else:
            self.link_error = "the studio was started without one"
        self._sessions: dict[int, ClientSession] = {}
        self._lock = threading.Lock()
        self._connected = threading.Condition(self._lock)
        self.warm_up = WarmUp(self.compile_gate, tuple(warm_up)).start()
        self.server = viser.ViserServer(host=host, port=port, label="shiftfeel studio", verbose=False)
        self.server.gui.configure_theme(control_width="large", show_share_button=False, brand_color=(28, 126, 214))
        self.server.gui.main_panel.dock_left()
        self.server.gui.main_panel.set_width(430)
        self.server.initial_camera.position = (-0.32, 0.0, 0.2)
        self.server.initial_camera.look_at = (0.0, 0.0, -0.03)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'localhost' if host == '0.0.0.0' else host}:{self.port}"

    def sessions(self) -> list[ClientSession]:
        """The connected clients' sessions, oldest first."""
        with self._lock:
            return [self._sessions[k] for k in sorted(self._sessions)]

    def wait_session(self, known: set[int], timeout_s: float) -> ClientSession:
        """Wait for a client whose id is not in `known` to connect (its GUI built); raises TimeoutError."""
        with self._connected:
            if not self._connected.wait_for(lambda: set(self._sessions) - known, timeout_s):
                raise TimeoutError(f"no new client connected within {timeout_s} s")
            return self._sessions[min(set(self._sessions) - known)]

    def client_ids(self) -> set[int]:
        with self._lock:
            return set(self._sessions)

    def _connect(self, client: viser.ClientHandle) -> None:
        profile, source = default_profile(self.start_profile)
        page.install(client)  # above the session's tabs: the render note; and the page script
        session = ClientSession(self, client, profile, source)
        with self._connected:
            self._sessions[client.client_id] = session
            self._connected.notify_all()

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            session = self._sessions.pop(client.client_id, None)
        if session is not None:
            session.close()

    def close(self) -> None:
        """Close every session (so none draws into a stopped server), stop serving, close the Zenoh link."""
        with self._lock:
            sessions, self._sessions = list(self._sessions.values()), {}
        for session in sessions:
            session.close()
        self.server.stop()
        if self.link is not None:
            self.link.close()
            self.link = None
