"""The author's Zenoh session to the rigs and its queries: push, live parameters, reset, active profiles,
discovery, status, e-stop and telemetry recording. Speaks the contract of `profiles.wire` only."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

import numpy as np
import zenoh
from zenoh import ext

from physics.errors import NoRigError, ProfileError, UserError
from profiles import Profile, wire

from .recording import RECORD_SUFFIXES, write_telemetry
from .results import PushResult, RecordSummary, Reply, RigInfo
from .updates import check_updates

MAX_RECORD_S = 3600.0
"""Longest recording (about 400 MB of records in memory at 1 kHz)."""
RECORD_GRACE_S = 5.0  # wall-clock time beyond `--seconds` a recording waits for the rig's records


class RigClient:
    """A Zenoh session that talks to rigs. Use `RigClient.open(config)` as a context manager.

    **Arguments:**

    - `session`: an open Zenoh session; the client closes it only when it opened it (`open`).
    - `prefix`: key prefix of the rigs (`wire.DEFAULT_PREFIX`).
    - `endpoints`: where the session connects, only for error messages.
    """

    def __init__(self, session: zenoh.Session, prefix: str = wire.DEFAULT_PREFIX, *, endpoints: Iterable[str] = ()):
        self._session = session
        self._prefix = wire.check_prefix(prefix)
        self._endpoints = list(endpoints)
        self._owns_session = False

    @classmethod
    def open(cls, config: zenoh.Config, prefix: str = wire.DEFAULT_PREFIX) -> RigClient:
        """Open a session from a configuration (`wire.zenoh_config` / `wire.config_from_args`)."""
        client = cls(wire.open_session(config), prefix, endpoints=wire.configured_endpoints(config))
        client._owns_session = True
        return client

    def __enter__(self) -> RigClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._owns_session:
            self._session.close()

    def keys(self, rig: str) -> wire.Keys:
        return wire.Keys(rig, self._prefix)

    def unreachable_hint(self) -> str:
        """Why nothing may have answered, when this session has no Zenoh peer or router at all ('' otherwise)."""
        info = self._session.info
        if info.peers_zid() or info.routers_zid():
            return ""
        where = ", ".join(self._endpoints) or "no endpoint"
        return f" (no Zenoh node reachable at {where}: nothing listens there, or it refused the credentials)"

    # ------------------------------------------------------------------ queries

    def push(self, profile: Profile, rig: str = "*", timeout_s: float = 2.0) -> PushResult:
        """Send a validated profile to one rig or every rig (`"*"`); the replies sorted by rig."""
        return self._query("profile", rig, wire.encode_profile(profile), timeout_s)

    def set_params(self, rig: str, updates: Mapping[str, object], timeout_s: float = 2.0) -> PushResult:
        """Change values of the active profile of one rig (or `"*"`), checked here first (`check_updates`)."""
        check_updates(updates)
        return self._query("params", rig, wire.encode_params(updates), timeout_s)

    def reset(self, rig: str, timeout_s: float = 2.0) -> PushResult:
        """Clear the latched FAULT of one rig (or `"*"`): each rig acks (ramping in again) or says why not."""
        return self._query("reset", rig, b"{}", timeout_s)

    def active_profiles(self, rig: str, timeout_s: float = 2.0) -> dict[str, Profile | UserError]:
        """The active profile of one rig (or of every rig, `"*"`), or the reason it has none, by rig id."""
        keys = self.keys(rig)
        out: dict[str, Profile | UserError] = {}
        for reply in self._session.get(
            f"{keys.params}?{wire.ACTIVE_PARAMETER}",
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=_check_timeout(timeout_s),
        ):
            if reply.ok is not None:
                rig_of_key = keys.rig_of(reply.ok.key_expr)
                if rig_of_key is None:
                    continue
                try:
                    out[rig_of_key] = wire.parse_profile_payload(reply.ok.payload)
                except ProfileError as e:
                    out[rig_of_key] = UserError(f"{rig_of_key}: unreadable active profile: {e.first_line}")
            elif not is_zenoh_timeout(reply):
                try:
                    rejection = wire.decode_reply(reply.err.payload, ok=False)
                except wire.WireError:
                    continue
                out[rejection.rig] = UserError(rejection.reason)
        return out

    def _query(self, op: str, rig: str, payload: bytes, timeout_s: float) -> PushResult:
        keys = self.keys(rig)
        received: list[tuple[Reply, str | None]] = []
        extra: list[Reply] = []
        handler = self._session.get(
            {"profile": keys.profile, "params": keys.params, "reset": keys.reset}[op],
            payload=payload,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=_check_timeout(timeout_s),
        )
        for reply in handler:  # ends when every matching rig has answered, or at the timeout
            if reply.ok is not None:
                rig_of_key = keys.rig_of(reply.ok.key_expr)
                payload_of, ok = reply.ok.payload, True
            elif is_zenoh_timeout(reply):  # Zenoh's own "Timeout" error: not a rig's answer
                continue
            else:
                rig_of_key, payload_of, ok = None, reply.err.payload, False
            try:
                decoded = wire.decode_reply(payload_of, ok=ok, rig=rig_of_key)
            except wire.WireError as e:
                extra.append(wire.Rejection(rig_of_key or "?", op, None, f"unreadable reply: {e}"))
                continue
            received.append((decoded, _replier_zid(reply)))
        announcers = self.announcers(rig, timeout_s=min(timeout_s, 1.0))
        replies: dict[str, Reply] = {}
        warnings: list[str] = []
        for decoded, replier in received:
            warning = wire.check_replier(decoded.rig, replier, announcers)
            if warning is None or decoded.rig not in replies:  # the announcing node's answer wins over others
                replies[decoded.rig] = decoded
            if warning is not None and warning not in warnings:
                warnings.append(warning)
        silent = tuple(r for r in sorted(announcers) if r not in replies)
        if rig != "*" and rig not in replies and rig not in silent:
            silent = (*silent, rig)
        return PushResult(tuple(sorted(replies.values(), key=lambda r: r.rig)) + tuple(extra), silent, tuple(warnings))

    # ------------------------------------------------------------------ discovery and status

    def online(self, rig: str = "*", timeout_s: float = 1.0) -> list[str]:
        """Ids of the rigs whose liveliness token is present, sorted."""
        return sorted(self.announcers(rig, timeout_s))

    def announcers(self, rig: str = "*", timeout_s: float = 1.0) -> dict[str, set[str]]:
        """The online rigs and, for each, the Zenoh ids of the nodes whose liveliness tokens announce it (empty
        for a token without an id)."""
        keys = self.keys(rig)
        found: dict[str, set[str]] = {}
        for reply in self._session.liveliness().get(keys.alive, timeout=_check_timeout(timeout_s)):
            if reply.ok is not None:
                rig_id = keys.rig_of(reply.ok.key_expr)
                if rig_id is not None:
                    zid = keys.announcer_of(reply.ok.key_expr)
                    found.setdefault(rig_id, set()).update({zid} if zid else set())
        return found

    def rigs(self, timeout_s: float = 1.0) -> list[RigInfo]:
        """Online rigs with their last status: asked of each rig (the reply names the node that sent it), else
        the late-joiner history of the status publisher."""
        deadline = time.monotonic() + _check_timeout(timeout_s)
        announcers = self.announcers("*", timeout_s)
        keys = self.keys("*")
        statuses: dict[str, wire.Status] = {}
        warnings: dict[str, list[str]] = {}
        for reply in self._session.get(
            keys.status,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=max(0.05, deadline - time.monotonic()),
        ):
            if reply.ok is None:
                continue
            try:
                status = wire.Status.from_bytes(reply.ok.payload)
            except wire.WireError:
                continue
            if status.rig not in announcers or keys.rig_of(reply.ok.key_expr) != status.rig:
                continue
            warning = wire.check_replier(status.rig, _replier_zid(reply), announcers)
            if warning:
                warnings.setdefault(status.rig, []).append(warning)
            statuses.setdefault(status.rig, status)
        missing = [r for r in announcers if r not in statuses]
        statuses.update(self.wait_status(missing, lambda s: True, max(0.0, deadline - time.monotonic())))
        for r in announcers:
            if r not in warnings and (w := wire.check_replier(r, None, announcers)):
                warnings[r] = [w]
        return [RigInfo(r, statuses.get(r), tuple(dict.fromkeys(warnings.get(r, ())))) for r in sorted(announcers)]

    def wait_status(
        self, rigs: Iterable[str], until: Callable[[wire.Status], bool], timeout_s: float
    ) -> dict[str, wire.Status]:
        """The first status of each rig for which `until(status)` holds, waiting at most `timeout_s`.

        The last published status of each rig arrives at once (publisher cache); later ones as published.
        """
        wanted = set(rigs)
        got: dict[str, wire.Status] = {}
        if not wanted:
            return got
        done = threading.Event()
        lock = threading.Lock()
        keys = self.keys("*")

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                status = wire.Status.from_bytes(sample.payload)
            except wire.WireError:
                return
            if status.rig not in wanted or keys.rig_of(sample.key_expr) != status.rig or not until(status):
                return
            with lock:
                got.setdefault(status.rig, status)
                if len(got) == len(wanted):
                    done.set()

        sub = ext.declare_advanced_subscriber(
            self._session,
            keys.status,
            on_sample,
            history=ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
        )
        try:
            done.wait(timeout_s)
        finally:
            sub.undeclare()
        with lock:
            return dict(got)

    # ------------------------------------------------------------------ e-stop

    def estop(
        self, rig: str = "*", reason: str = "e-stop from the author", timeout_s: float = 1.0
    ) -> dict[str, wire.Status | None]:
        """Stop one rig or every rig now, then wait for each online one to report FAULT.

        Returns each online rig's FAULT status, or None where none came within `timeout_s`.
        """
        keys = self.keys(rig)
        self._session.put(
            keys.estop,
            wire.encode_estop(reason),
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        online = self.online(rig, timeout_s)
        faults = self.wait_status(online, lambda s: s.state == "FAULT", timeout_s)
        return {r: faults.get(r) for r in online}

    # ------------------------------------------------------------------ telemetry

    def record(self, rig: str, seconds: float, out_path: str | Path, timeout_s: float = 1.0) -> RecordSummary:
        """Record a rig's telemetry for `seconds` into an MF4 (`.mf4`, asammdf) or CSV (`.csv`) file."""
        wire.check_rig_id(rig)
        path = Path(out_path)
        if path.suffix.lower() not in RECORD_SUFFIXES:
            raise UserError(f"--out {out_path}: the file must end in {' or '.join(RECORD_SUFFIXES)}")
        if not path.parent.is_dir():
            raise UserError(f"--out {out_path}: no such directory {path.parent}")
        if not 0.0 < seconds <= MAX_RECORD_S:
            raise UserError(f"--seconds {seconds}: must be in (0, {MAX_RECORD_S:g}]")
        if rig not in self.online(rig, timeout_s):
            raise NoRigError(f"rig {rig} is not online{self.unreachable_hint()}")
        chunks: list[np.ndarray] = []
        bad = [0]

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                chunks.append(wire.decode_telemetry(sample.payload))
            except wire.WireError:
                bad[0] += 1

        sub = self._session.declare_subscriber(self.keys(rig).telemetry, on_sample)
        try:
            # until the records received span `seconds` of the rig's time (the first batch arrives some time
            # after the subscription), bounded by the wall clock should the rig stall or stop
            end = time.monotonic() + seconds + RECORD_GRACE_S
            while time.monotonic() < end:
                if chunks and chunks[-1]["time_s"][-1] - chunks[0]["time_s"][0] >= seconds:
                    break
                threading.Event().wait(0.02)  # batches arrive every few ms; poll what the callback appended
        finally:
            sub.undeclare()
        if not chunks:
            raise NoRigError(f"rig {rig} sent no telemetry in {seconds:g} s")
        received = np.concatenate(chunks)
        received = received[received["time_s"] <= received["time_s"].min() + seconds + 1e-6]  # the window, s
        lost, duplicates = wire.count_lost(received["seq"])
        records = received[np.unique(received["seq"], return_index=True)[1]]
        write_telemetry(records, path, rig)
        return RecordSummary(
            path,
            len(records),
            lost,
            duplicates,
            bad[0],
            int(records["seq"][0]),
            int(records["seq"][-1]),
            float(records["time_s"][-1] - records["time_s"][0]),
        )


def is_zenoh_timeout(reply: zenoh.Reply) -> bool:
    """Whether an error reply is Zenoh's own end of a query at its timeout, not a rig's answer.

    Zenoh's is the text `Timeout` (encoding `zenoh/string`); eclipse-zenoh 1.10 may give it a replier id, so
    the id alone does not tell. A rig's rejection is JSON (`application/json`).
    """
    if reply.err is None:
        return False
    if reply.replier_id is None:
        return True
    err = reply.err
    return (
        err.encoding != zenoh.Encoding.APPLICATION_JSON
        and len(err.payload) < 64
        and (err.payload.to_bytes().strip().lower().startswith(b"timeout"))
    )


def _replier_zid(reply: zenoh.Reply) -> str | None:
    rid = reply.replier_id
    return None if rid is None else str(rid.zid)


def _check_timeout(timeout_s: float) -> float:
    if not 0.0 < timeout_s <= 60.0:
        raise UserError(f"--timeout {timeout_s}: must be in (0, 60] s")
    return float(timeout_s)
