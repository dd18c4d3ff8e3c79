"""The rig's Zenoh side: liveliness, the profile and params queryables, status, telemetry, e-stop.

`RigNode` runs in the rig's supervisor process, never in the 1 kHz loop process. It talks to the loop
through a `RigBackend` (the supervisor's mailbox and telemetry ring). The keys and payloads are those
of `profiles.wire`.

Threads: Zenoh runs each callback (profile, params, e-stop) on its own Python thread; they only parse,
validate and hand off to the backend. One publisher thread of the node reads telemetry and status from
the backend and publishes them. Nothing here blocks on the network.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np
import zenoh
from zenoh import ext

from physics import REGISTRY
from physics.errors import UserError
from profiles import Profile, wire
from profiles.stability import validate

log = logging.getLogger(__name__)

LOG_REPEAT_S = 5.0
"""Identical log lines within this time are counted, not written; the next one written says how many."""


class RigBackend(Protocol):
    """What the Zenoh side needs from the rig supervisor.

    Every method must return quickly (a hand-off to the loop process, a read of shared memory): they are
    called from Zenoh's callback threads and from the node's publisher thread, possibly at the same time.
    `load_profile` and `set_params` are never called concurrently with each other.
    """

    def load_profile(self, profile: Profile) -> None:
        """Hand a validated profile to the loop (which crossfades to it).

        Raises `profiles.UserError(reason)` when the rig refuses it (e.g. a kind it has not compiled, or
        limits over the rig's own), or `profiles.ProfileError` naming the field.
        """
        ...

    def set_params(self, updates: dict[str, object]) -> Profile:
        """Apply `{dotted name: value}` to the active profile (checked with `Profile.with_values`) and
        return the new active profile. Raises `ProfileError` naming the field, or `UserError` (no active
        profile, refused by the rig)."""
        ...

    def active_profile(self) -> Profile | None:
        """The profile being rendered, or None before the first one."""
        ...

    def status(self) -> dict:
        """JSON-able status: `state` (one of `wire.RIG_STATES`), `active` (`wire.ActiveProfile.of(p)
        .to_dict()` or None), `faults` (list of text), `loop` (flat dict of loop statistics)."""
        ...

    def read_telemetry(self) -> np.ndarray:
        """(n,) records of `wire.TELEMETRY_DTYPE` produced since the previous call (n may be 0)."""
        ...

    def estop(self, reason: str) -> None:
        """Go to FAULT now (force ramps to zero), with `reason` published in the faults."""
        ...

    def reset_fault(self) -> str:
        """Clear a latched FAULT once its cause is gone (back through INIT with the ramp-in); what was done.
        Raises `profiles.UserError(reason)` when refused (not in FAULT, the cause remains)."""
        ...


def warm_validator(rig_id: str, active: Profile | None) -> float:
    """Validate `active` (or the stock default when `active` has no physical design): the stability check
    compiles its simulation once per step bucket, which takes seconds; done before the rig goes online, a push
    is answered in the time of a check. Returns the seconds it took; a failing profile is logged, not raised."""
    from profiles import DEFAULT_PROFILE, resolve_profile

    checks_step = active is not None and REGISTRY[active.kind].physical_design
    profile = active if checks_step else resolve_profile(DEFAULT_PROFILE)
    t0 = time.monotonic()
    try:
        validate(profile)
    except UserError as e:
        log.warning("rig %s: the active profile fails validation: %s", rig_id, wire.printable(e, 300))
    took = time.monotonic() - t0
    log.info("rig %s: validator ready in %.1f s", rig_id, took)
    return took


class ValidatorWarmUp:
    """`warm_validator` on a thread of its own, so that it overlaps the rig's start-up (the loop process
    loads its renderers on its CPU meanwhile); `wait()` joins it and raises what it raised.

    Use: `warm = ValidatorWarmUp(rig_id, profile).start()`, start the rig, `warm.wait()`, then a
    `RigNode(..., warm_validator=False)`.
    """

    def __init__(self, rig_id: str, active: Profile | None):
        self._args = (rig_id, active)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="validator-warm-up", daemon=True)

    def _run(self) -> None:
        try:
            warm_validator(*self._args)
        except BaseException as e:  # noqa: BLE001 (handed to the caller's thread by `wait`)
            self._error = e

    def start(self) -> ValidatorWarmUp:
        self._thread.start()
        return self

    def wait(self) -> None:
        """Until the warm-up has finished; raises the exception it ended with, if any."""
        self._thread.join()
        if self._error is not None:
            raise self._error


@dataclass
class NodeCounters:
    """What the node has done since it started; published in the status as `node`."""

    accepted: int = 0
    rejected: int = 0
    estops: int = 0
    telemetry_records: int = 0
    telemetry_batches: int = 0
    status_published: int = 0
    backend_errors: int = 0
    internal_errors: int = 0
    oversized: int = 0


class RepeatFilter:
    """Rate-limits identical log lines: the first of a text is written, repeats within `period_s` are counted,
    and the first line written after the period says how many were left out. Thread-safe; bounded memory."""

    MAX_TEXTS = 256

    def __init__(self, period_s: float = LOG_REPEAT_S, clock=time.monotonic):
        self.period_s = period_s
        self._clock = clock
        self._lock = threading.Lock()
        self._seen: dict[str, list[float]] = {}  # text: [time written, left out since]

    def __call__(self, logger: logging.Logger, level: int, text: str) -> None:
        now = self._clock()
        with self._lock:
            entry = self._seen.get(text)
            if entry is not None and now - entry[0] < self.period_s:
                entry[1] += 1
                return
            left_out = int(entry[1]) if entry is not None else 0
            if len(self._seen) >= self.MAX_TEXTS:
                self._seen.clear()
            self._seen[text] = [now, 0]
        suffix = f" (and {left_out} more like it in {self.period_s:g} s)" if left_out else ""
        logger.log(level, "%s%s", text, suffix)


class RigNode:
    """The Zenoh side of one rig, on an open session. Use as a context manager (or `start` / `close`).

    **Arguments:**

    - `session`: an open Zenoh session (from `wire.open_session(wire.config_from_args(args, "rig"))`);
      the node does not close it.
    - `rig_id`: the rig's id in the key space (`wire.check_rig_id`).
    - `backend`: the supervisor, see `RigBackend`.
    - `prefix`: key prefix, `wire.DEFAULT_PREFIX` unless several installations share a network.
    - `telemetry_period_s`: how often telemetry is read and published. 0.02 s gives batches of 20 records
      at 1 kHz: shorter adds messages, longer adds latency to live plots.
    - `status_period_s`: status is published on every change of state, profile or faults, and at least
      this often (loop statistics). 0.2 s (5 Hz) is plenty for a UI.
    - `warm_validator`: compile the stability check before the rig goes online (seconds once, then cached by
      JAX); without it the first physical profile pushed waits for the compile.
    """

    def __init__(
        self,
        session: zenoh.Session,
        rig_id: str,
        backend: RigBackend,
        *,
        prefix: str = wire.DEFAULT_PREFIX,
        telemetry_period_s: float = 0.02,
        status_period_s: float = 0.2,
        warm_validator: bool = True,
    ):
        if not 0.001 <= telemetry_period_s <= 1.0:
            raise UserError(f"telemetry period {telemetry_period_s} s is outside [0.001, 1] s")
        if not telemetry_period_s <= status_period_s <= 60.0:
            raise UserError(f"status period {status_period_s} s is outside [telemetry period, 60] s")
        self.rig_id = wire.check_rig_id(rig_id)
        self.keys = wire.Keys(rig_id, prefix)
        self.counters = NodeCounters()
        self._session = session
        self._backend = backend
        self._telemetry_period_s = telemetry_period_s
        self._status_period_s = status_period_s
        self._apply_lock = threading.Lock()
        self._count_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = False
        self._status_seq = 0
        self._last_status_key: tuple | None = None
        self._backend_errors: dict[str, int] = {}
        self._repeats = RepeatFilter()
        self._last_status: bytes | None = None
        self._warm = warm_validator
        self._declared: list[object] = []
        self._token: zenoh.LivelinessToken | None = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle

    def __enter__(self) -> RigNode:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> RigNode:
        """Compile the validator, declare everything; the liveliness token goes last, so a rig that is seen
        online answers (and a first push is not answered after the client's timeout)."""
        if self._thread is not None:
            raise RuntimeError("RigNode already started")
        if self._warm:
            self._warm_validator()
        s = self._session
        self._declared.append(s.declare_subscriber(self.keys.estop, self._on_estop))
        self._declared.append(s.declare_queryable(self.keys.profile, self._on_profile))
        self._declared.append(s.declare_queryable(self.keys.params, self._on_params))
        self._declared.append(s.declare_queryable(self.keys.reset, self._on_reset))
        self._declared.append(s.declare_queryable(self.keys.status, self._on_status_query))
        self._status_pub = ext.declare_advanced_publisher(
            s,
            self.keys.status,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            cache=ext.CacheConfig(1),
            publisher_detection=True,
        )
        self._telemetry_pub = s.declare_publisher(
            self.keys.telemetry,
            encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        self._declared += [self._status_pub, self._telemetry_pub]
        self._publish_status(force=True)
        self._token = s.liveliness().declare_token(self.keys.alive_of(str(s.zid())))
        self._thread = threading.Thread(target=self._run, name=f"zenoh-rig-{self.rig_id}", daemon=True)
        self._thread.start()
        return self

    def _warm_validator(self) -> None:
        warm_validator(self.rig_id, self._backend.active_profile())

    def close(self) -> None:
        """Withdraw the liveliness token, stop publishing, undeclare everything (e-stop subscriber last)."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        self._stop = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            if self._thread.is_alive():
                log.error("rig %s: publisher thread did not stop within 2 s", self.rig_id)
        for entity in reversed(self._declared):
            entity.undeclare()  # type: ignore[attr-defined]
        self._declared.clear()

    def status_changed(self) -> None:
        """Ask for a status publication now (the supervisor calls it on a state change or fault)."""
        self._wake.set()

    # ------------------------------------------------------------------ Zenoh callbacks

    def _on_profile(self, query: zenoh.Query) -> None:
        with query:
            try:
                profile = wire.parse_profile_payload(query.payload)
                validate(profile)  # stability, exactly as `shiftfeel validate`, before the loop crossfades
                with self._apply_lock:
                    self._backend.load_profile(profile)
            except UserError as e:  # ProfileError is one too: every refusal names its field or reason
                self._reject(query, "profile", e)
                return
            except Exception as e:  # noqa: BLE001 (a query must always get an answer; the rig keeps rendering)
                self._internal_error(query, "profile", e)
                return
            self._accept(query, self.keys.profile, wire.Ack.of(self.rig_id, "profile", profile))

    def _on_params(self, query: zenoh.Query) -> None:
        with query:
            try:
                if wire.ACTIVE_PARAMETER in query.parameters and query.payload is None:
                    self._reply_active(query)
                    return
                updates = wire.parse_params_payload(query.payload)
                with self._apply_lock:
                    active = self._backend.active_profile()
                    if active is not None:
                        validate(active.with_values(updates, where="params"))
                    profile = self._backend.set_params(updates)
            except UserError as e:
                self._reject(query, "params", e)
                return
            except Exception as e:  # noqa: BLE001 (a query must always get an answer; the rig keeps rendering)
                self._internal_error(query, "params", e)
                return
            self._accept(query, self.keys.params, wire.Ack.of(self.rig_id, "params", profile))

    def _on_reset(self, query: zenoh.Query) -> None:
        """`reset`: any payload (it is not read); ack with the profile that ramps in, or the refusal's reason."""
        with query:
            try:
                with self._apply_lock:
                    done = self._backend.reset_fault()
                    profile = self._backend.active_profile()
                if profile is None:
                    raise UserError("no active profile")
            except UserError as e:
                self._reject(query, "reset", e)
                return
            log.warning("rig %s: reset over Zenoh: %s", self.rig_id, done)
            self._accept(query, self.keys.reset, wire.Ack.of(self.rig_id, "reset", profile))

    def _on_status_query(self, query: zenoh.Query) -> None:
        """The last published status, as a reply (which names this node: `shiftfeel rigs` checks it)."""
        with query:
            body = self._last_status
            if body is not None:
                try:
                    query.reply(self.keys.status, body, encoding=zenoh.Encoding.APPLICATION_JSON)
                except zenoh.ZError as e:
                    self._log(logging.WARNING, f"rig {self.rig_id}: could not send the status: {e}")

    def _reply_active(self, query: zenoh.Query) -> None:
        """The active profile as JSON (what `shiftfeel set` validates its change against before sending it)."""
        active = self._backend.active_profile()
        if active is None:
            raise UserError("no active profile to change")
        try:
            query.reply(self.keys.params, wire.encode_profile(active), encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError as e:
            self._log(logging.WARNING, f"rig {self.rig_id}: could not send the active profile: {e}")

    def _internal_error(self, query: zenoh.Query, op: str, error: Exception) -> None:
        """An exception no check foresaw: counted, logged (rate-limited), and answered with its type."""
        self._count("internal_errors")
        self._log(logging.ERROR, f"rig {self.rig_id}: {op} query raised {type(error).__name__}: {error}")
        self._reject(query, op, UserError(f"the rig could not handle the {op} payload ({type(error).__name__})"))

    def _log(self, level: int, text: str) -> None:
        self._repeats(log, level, wire.printable(text, 400))

    def _count(self, name: str, n: int = 1) -> None:
        with self._count_lock:
            setattr(self.counters, name, getattr(self.counters, name) + n)

    def _accept(self, query: zenoh.Query, key: str, ack: wire.Ack) -> None:
        self._count("accepted")
        self._wake.set()
        try:
            query.reply(key, ack.to_bytes(), encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError as e:
            log.warning("rig %s: could not send the ack: %s", self.rig_id, e)

    def _reject(self, query: zenoh.Query, op: str, error: UserError) -> None:
        self._count("rejected")
        rejection = wire.Rejection.of(self.rig_id, op, error)
        self._log(logging.INFO, f"rig {self.rig_id}: rejected {op}: {rejection.reason}")
        try:
            query.reply_err(rejection.to_bytes(), encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError as e:
            self._log(logging.WARNING, f"rig {self.rig_id}: could not send the rejection: {e}")

    def _on_estop(self, sample: zenoh.Sample) -> None:
        # Any sample stops the rig, whatever it carries; its reason is read only when within the size limit.
        reason = wire.parse_estop(sample.payload)
        self._backend.estop(reason)
        self._count("estops")
        self._log(logging.WARNING, f"rig {self.rig_id}: {reason}")
        self._wake.set()

    # ------------------------------------------------------------------ publisher thread

    def _run(self) -> None:
        next_status = time.monotonic() + self._status_period_s
        while not self._stop:
            self._wake.wait(self._telemetry_period_s)
            self._wake.clear()
            if self._stop:
                break
            try:
                self._publish_telemetry()
                now = time.monotonic()
                if self._publish_status(force=now >= next_status):
                    next_status = now + self._status_period_s
            except zenoh.ZError as e:
                log.error("rig %s: publishing failed, node stops publishing: %s", self.rig_id, e)
                return

    def _publish_telemetry(self) -> None:
        records = self._backend.read_telemetry()
        if records.dtype != wire.TELEMETRY_DTYPE or records.ndim != 1:
            self._backend_error("telemetry has dtype %s, not TELEMETRY_DTYPE", records.dtype)
            return
        for i in range(0, len(records), wire.MAX_TELEMETRY_RECORDS):
            batch = records[i : i + wire.MAX_TELEMETRY_RECORDS]
            self._telemetry_pub.put(wire.encode_telemetry(batch))
            self._count("telemetry_records", len(batch))
            self._count("telemetry_batches")

    def _backend_error(self, message: str, *args: object) -> None:
        """Count a contract violation of the backend; log the first of each kind and then every 1000th."""
        self._count("backend_errors")
        seen = self._backend_errors[message] = self._backend_errors.get(message, 0) + 1
        if seen % 1000 == 1:
            log.error("rig %s: backend " + message + " (%d times)", self.rig_id, *args, seen)

    def _publish_status(self, force: bool) -> bool:
        """Publish when forced or when state, profile or faults changed; True when published."""
        body = dict(self._backend.status())
        with self._count_lock:
            node = asdict(self.counters)
        body.update(rig=self.rig_id, seq=self._status_seq, time_s=time.time(), node=node)
        try:
            status = wire.Status.from_dict(body)
        except wire.WireError as e:
            self._backend_error("status does not follow the contract: %s", e)
            return False
        key = (status.state, status.active, status.faults)
        if not force and key == self._last_status_key:
            return False
        self._last_status_key = key
        self._status_seq += 1
        self._count("status_published")
        self._last_status = status.to_bytes()
        self._status_pub.put(self._last_status)
        return True
