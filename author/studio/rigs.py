"""The studio's one Zenoh session, shared by every browser client: rigs online, their status, telemetry.

Speaks `profiles.wire` through `author.rig_client.RigClient` (push, live parameters, e-stop) and keeps
three subscriptions open: liveliness (which rigs are online, with history so rigs already up count),
status (an advanced subscriber that gets each rig's last status at once), and telemetry (the last
`TELEMETRY_WINDOW_S` of records per rig). Zenoh callbacks only decode and store under a lock; clients
read snapshots from their own threads and see `version` change when the rig list or a status changed.
"""

from __future__ import annotations

import threading
from collections import deque

import numpy as np
import zenoh
from zenoh import ext

from author.rig_client import RigClient
from profiles import wire

TELEMETRY_WINDOW_S = 5.0
MAX_RECORDS = 12000
"""Records kept per rig (5 s at 1 kHz with room for a faster rig)."""


class RigLink:
    """A Zenoh session for the studio. Use `RigLink.open(config)`; `close()` when done.

    **Arguments:**

    - `session`: an open session (closed by `close`).
    - `prefix`: key prefix of the rigs.
    - `endpoints`: where the session connects, for messages.
    """

    def __init__(self, session: zenoh.Session, prefix: str = wire.DEFAULT_PREFIX, endpoints: tuple[str, ...] = ()):
        self._session = session
        self.endpoints = endpoints
        self.client = RigClient(session, prefix, endpoints=endpoints)
        self._keys = wire.Keys("*", prefix)
        self._lock = threading.Lock()
        self._online: set[str] = set()
        self._status: dict[str, wire.Status] = {}
        self._telemetry: dict[str, deque[np.ndarray]] = {}
        self._counts: dict[str, int] = {}
        self._version = 0
        self._bad_samples = 0
        self._subs = [
            session.liveliness().declare_subscriber(self._keys.alive, self._on_alive, history=True),
            ext.declare_advanced_subscriber(
                session,
                self._keys.status,
                self._on_status,
                history=ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
            ),
            session.declare_subscriber(self._keys.telemetry, self._on_telemetry),
        ]

    @classmethod
    def open(cls, config: zenoh.Config, prefix: str = wire.DEFAULT_PREFIX) -> RigLink:
        """Open the session of a configuration (`wire.config_from_args(args, "author")`)."""
        return cls(wire.open_session(config), prefix, tuple(wire.configured_endpoints(config)))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
        self._session.close()

    # ------------------------------------------------------------------ reading

    @property
    def version(self) -> int:
        """Bumped whenever a rig comes or goes or publishes a status."""
        with self._lock:
            return self._version

    def rigs(self) -> list[tuple[str, wire.Status | None]]:
        """Online rigs, sorted, with their last status."""
        with self._lock:
            return [(r, self._status.get(r)) for r in sorted(self._online)]

    def status(self, rig: str) -> wire.Status | None:
        with self._lock:
            return self._status.get(rig)

    def telemetry(self, rig: str) -> np.ndarray:
        """The last `TELEMETRY_WINDOW_S` of a rig's records (sorted by seq), possibly empty."""
        with self._lock:
            chunks = list(self._telemetry.get(rig, ()))
        if not chunks:
            return wire.empty_telemetry(0)
        records = np.concatenate(chunks)
        records = records[np.argsort(records["seq"], kind="stable")]
        return records[records["time_s"] >= records["time_s"][-1] - TELEMETRY_WINDOW_S]

    def unreachable_hint(self) -> str:
        return self.client.unreachable_hint()

    # ------------------------------------------------------------------ Zenoh callbacks (fast, no I/O)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        rig = self._keys.rig_of(sample.key_expr)
        if rig is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._online.discard(rig)
                self._telemetry.pop(rig, None)
                self._counts.pop(rig, None)
            else:
                self._online.add(rig)
            self._version += 1

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            status = wire.Status.from_bytes(sample.payload)
        except wire.WireError:
            with self._lock:
                self._bad_samples += 1
            return
        if self._keys.rig_of(sample.key_expr) != status.rig:
            return
        with self._lock:
            self._status[status.rig] = status
            self._version += 1

    def _on_telemetry(self, sample: zenoh.Sample) -> None:
        rig = self._keys.rig_of(sample.key_expr)
        if rig is None:
            return
        try:
            records = wire.decode_telemetry(sample.payload)
        except wire.WireError:
            with self._lock:
                self._bad_samples += 1
            return
        with self._lock:
            chunks = self._telemetry.setdefault(rig, deque())
            chunks.append(records)
            count = self._counts.get(rig, 0) + len(records)
            while chunks and count - len(chunks[0]) >= MAX_RECORDS:
                count -= len(chunks.popleft())
            self._counts[rig] = count
