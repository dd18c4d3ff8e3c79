"""The demo's rig: the `shiftfeel rig --virtual` process, the author's Zenoh session to it, the turns of the
presentation (push, wait for the hand's shifts), the telemetry received and the summary of the run."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import TextIO

from author.demo_text import WAITING, rig_stage, waiting_for
from physics.errors import DemoError
from profiles import Profile

WARM_UP_PROFILE = "presentation-demo"  # the rig starts on it; the first demo profile is of the other kind
RIG_START_TIMEOUT_S = 180.0  # twice the slowest cold start measured (docs/performance.md)
RIG_LIFETIME_S = 900.0  # the scripted hand's sequence lasts this long past the presentation: the rig ends by
# itself (the hand has finished) should this process die without stopping it
MIN_TURN_S = 3.0  # a turn must hold at least one shift from neutral (the hand takes about 1.5 s per step)
QUIET_S = 4.0  # longest time the start-up goes without a line of output
PUSH_TIMEOUT_S = 20.0  # three times the slowest ack measured on a loaded machine (6.4 s at load 9: docs/performance.md)
OVERTIME_FRACTION = 0.5  # the presentation may run this share of --seconds longer for turns without a
# synchronization (a slow hand on a loaded machine): the demo then completes with a comparison per profile
CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 100, "period_increase_factor": 1.5}
OFFLINE_RESERVE_S = 15.0  # the replay of every turn and the rig's shutdown
NEUTRAL_M = 0.002
NEUTRAL_HOLD_RECORDS = 20  # the knob in neutral for 20 ms: it has arrived
NEUTRAL_FRESH_S = 0.15  # ... and was out of neutral this recently: it has just arrived
NEUTRAL_WAIT_S = 4.0  # longer than a gear-neutral-gear cycle of the hand
SYNC_CHECK_S = 0.2  # a turn without a synchronization yet is extended in steps of this
STOP_TIMEOUT_S = 15.0
DRIVER_FORCE_N = 100.0  # a determined hand: every library synchronizer releases below it
TELEMETRY_PERIOD_S = 1e-3


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _driver_sequence(seconds: float) -> str:
    """N-1-N-2-... long enough for `seconds` (the hand takes at least 0.5 s per step)."""
    steps = ["N"]
    while len(steps) < 2 * seconds + 4:
        steps += ["1", "N", "2", "N"]
    return "-".join(steps)


class DemoRun:
    """One presentation: the rig process, the author's Zenoh session, the turns, the telemetry and the summary."""

    def __init__(self, args: argparse.Namespace, profiles: list[Profile], port: int, out: TextIO):
        self.args = args
        self.profiles = profiles
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.out = out  # where the stages go: stdout, or stderr under --json
        self.t0 = time.monotonic()
        self.deadline = math.inf  # the end of the presentation, set once the rig runs (`run`)
        self.startup: dict[str, float] = {}  # seconds from the demo's start: rig_running, first_ack
        self.overtime_left = OVERTIME_FRACTION * args.seconds  # for turns without a synchronization yet
        self.overtime_s = 0.0
        self.proc: subprocess.Popen | None = None
        self.session = None
        self.client = None
        self.sub = None
        self.status_sub = None
        self.status = None  # the rig's latest status (`wire.Status`)
        self._status_changed = threading.Event()
        self.chunks: list = []
        self.records = None
        self.lost = 0
        self.lock = threading.Lock()
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 (the rig's output; closed with the process)
        self._stdout = tempfile.TemporaryFile()  # noqa: SIM115
        self._stderr_read = 0
        self.rig_summary: dict | None = None
        self.renderers: dict = {}
        self._compiling: threading.Thread | None = None
        self._compile_error: BaseException | None = None

    def stage(self, text: str) -> None:
        """One line of progress, with the seconds since the demo started."""
        print(f"[{time.monotonic() - self.t0:6.1f} s] {text}", file=self.out, flush=True)

    # ------------------------------------------------------------------ processes

    def _start_rig(self) -> None:
        # no --duration: the demo ends the rig (SIGTERM in `close`); the hand's sequence bounds an orphaned rig
        steps = _driver_sequence(RIG_START_TIMEOUT_S + self.args.seconds + RIG_LIFETIME_S)
        cmd = [sys.executable, "-m", "author.cli", "rig", "--virtual", "--json"]
        cmd += ["--driver", steps, "--driver-force", f"{DRIVER_FORCE_N:g}", "--profile", WARM_UP_PROFILE]
        cmd += ["--rig-id", self.args.rig_id, "--listen", self.endpoint]
        root = Path(__file__).resolve().parents[2]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")]))}
        self.proc = subprocess.Popen(
            cmd, cwd=root, env=env, stdout=self._stdout, stderr=self._stderr, stdin=subprocess.DEVNULL
        )

    def close(self) -> None:
        """Stop the subscriber, the session and the rig process (SIGTERM, bounded wait, then SIGKILL)."""
        for sub in (self.sub, self.status_sub):
            if sub is not None:
                with contextlib.suppress(Exception):
                    sub.undeclare()
        self.sub = self.status_sub = None
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        if self.proc is not None and self.rig_summary is None:
            self.rig_summary = self._read_summary()

    def _read_summary(self) -> dict | None:
        self._stdout.seek(0)
        for line in reversed(self._stdout.read().decode(errors="replace").splitlines()):
            with contextlib.suppress(ValueError):
                d = json.loads(line)
                if isinstance(d, dict) and "ticks" in d:
                    return d
        return None

    def _rig_lines(self) -> list[str]:
        """The rig's log lines written since the last call."""
        self._stderr.seek(self._stderr_read)
        data = self._stderr.read()
        cut = data.rfind(b"\n") + 1
        self._stderr_read += cut
        return [ln for ln in data[:cut].decode(errors="replace").splitlines() if ln.strip()]

    def rig_cause(self) -> str:
        """The rig's own last error or fault line, appended to the demo's one-line error ('' when none)."""
        self._stderr.seek(0)
        lines = [ln for ln in self._stderr.read().decode(errors="replace").splitlines() if ln.strip()]
        causes = [ln for ln in lines if ln.startswith(("error", "ERROR")) or "FAULT" in ln]
        return f" (the rig: {causes[-1].strip()})" if causes else ""

    def _faulted(self) -> str:
        """The rig's fault reason while its status says FAULT (latched until a reset), else ''."""
        st = self.status
        if st is None or st.state != "FAULT":
            return ""
        return st.faults[-1] if st.faults else "no reason given"

    def _left(self) -> float:
        return self.deadline - time.monotonic()

    def _check_rig(self) -> None:
        if self.proc is not None and self.proc.poll() is not None:
            raise DemoError(f"the rig process ended with exit status {self.proc.returncode}")

    # ------------------------------------------------------------------ the run

    def run(self) -> dict:
        """Start the rig, present the profiles in turn, stop the rig and compare: the demo's summary."""
        self.stage(
            f"starting the rig: the 1 kHz loop, a virtual actuator with a scripted hand, Zenoh on {self.endpoint}"
        )
        self._start_rig()
        self._connect()
        self._wait_running()
        self.startup["rig_running_s"] = round(time.monotonic() - self.t0, 3)
        self.deadline = time.monotonic() + self.args.seconds
        self._compiling = threading.Thread(target=self._compile_renderers, name="demo-compile", daemon=True)
        self._compiling.start()  # the replay's renderers, while the rig presents (the rig's compile is cached)
        turns = self._present()
        self.stage("stopping the rig")
        self.close()
        self.records = self._records()
        self._compiling.join()
        if self._compile_error is not None:
            raise DemoError(f"compiling the offline renderers: {self._compile_error}")
        self.stage(f"replaying the recorded knob motion ({len(self.records)} ticks) through the model")
        return self._summary(turns, self.records, self.renderers)

    def _connect(self) -> None:
        """The author's Zenoh session to the rig, its client, and the telemetry and status subscribers."""
        from zenoh import ext

        from author.rig_client import RigClient
        from profiles import wire

        cfg = wire.zenoh_config(connect=[self.endpoint])
        # the rig listens only once its loop runs: retry the connection often (Zenoh's default backs off to
        # 4 s between tries, which would hold the first status up to 4 s after the rig runs)
        cfg.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
        self.session = wire.open_session(cfg)
        self.client = RigClient(self.session, wire.DEFAULT_PREFIX, endpoints=[self.endpoint])
        keys = wire.Keys(self.args.rig_id)
        self.sub = self.session.declare_subscriber(keys.telemetry, self._on_telemetry)
        self.status_sub = ext.declare_advanced_subscriber(
            self.session,
            keys.status,
            self._on_status,
            history=ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
        )

    def _present(self) -> list[tuple[Profile, float, float]]:
        """The turns: each profile pushed when the knob has just arrived in neutral, then felt for its share of
        the time (longer where no synchronization has completed yet). Returns (profile, push time, ack s)."""
        turn_s = (self._left() - OFFLINE_RESERVE_S) / len(self.profiles)  # at least MIN_TURN_S: checked in run()
        end = time.monotonic() + len(self.profiles) * turn_s
        turns = []
        for i, profile in enumerate(self.profiles):
            if self._faulted():
                self.stage(f"the rig is in FAULT ({self._faulted()}): the presentation ends here")
                break
            self._wait_neutral(first=i == 0)
            first_chunk = len(self.chunks)
            sent = time.perf_counter()
            result = self.client.push(profile, self.args.rig_id, timeout_s=PUSH_TIMEOUT_S)
            ack = next((r for r in result.replies if r.rig == self.args.rig_id), None)
            if ack is None or not ack.ok:
                raise DemoError(f"{profile.id}: {ack if ack is not None else 'no answer from the rig'}")
            ack_s = time.perf_counter() - sent
            if i == 0:
                self.startup["first_ack_s"] = round(time.monotonic() - self.t0, 3)
            turns.append((profile, sent, ack_s))
            self.stage(f"pushed {profile.id} ({profile.kind}): acknowledged in {ack_s * 1e3:.0f} ms; the hand shifts")
            later = len(self.profiles) - 1 - i
            self._wait_until(time.monotonic() + (end - time.monotonic()) / (later + 1))
            planned = end - later * MIN_TURN_S
            if not self._wait_synchronization(profile.kind, first_chunk, planned) and not self._faulted():
                self.stage(
                    f"{profile.id}: no synchronization completed yet (a slow hand on a busy machine); "
                    f"waiting up to {self.overtime_left:.0f} s more"
                )
                self._wait_synchronization(profile.kind, first_chunk, planned + self.overtime_left)
                used = max(0.0, time.monotonic() - planned)
                self.overtime_left = max(0.0, self.overtime_left - used)
                self.overtime_s += used
                end += used  # the later turns keep their time
        return turns

    def _compile_renderers(self) -> None:
        try:
            from physics.render import Renderer

            t = time.monotonic()
            for p in self.profiles:
                if p.kind not in self.renderers:
                    r = Renderer(p.kind, TELEMETRY_PERIOD_S)
                    r.warm_up(p)
                    self.renderers[p.kind] = r
            self.stage(f"offline renderers ready ({', '.join(self.renderers)}, {time.monotonic() - t:.1f} s)")
        except Exception as e:  # noqa: BLE001 (reported by `run` as the demo's one-line error)
            self._compile_error = e

    def _wait_running(self) -> None:
        """Until the rig reports RUNNING, relaying its start-up stages (its log) and saying what it waits for."""
        limit = RIG_START_TIMEOUT_S
        end = time.monotonic() + limit
        last = None
        said = since = time.monotonic()
        waiting = "the rig process imports its modules"
        while time.monotonic() < end:
            self._check_rig()
            for line in self._rig_lines():
                text = rig_stage(line)
                if text:
                    self.stage(text)
                    said = since = time.monotonic()
                    waiting = WAITING.get(text, waiting)
            got = self.status
            if got is not None and got.state == "RUNNING":
                self.stage(f"the rig is RUNNING ({time.monotonic() - self.t0:.1f} s after the demo started)")
                return
            last = got or last
            if time.monotonic() - said > QUIET_S:
                self.stage(
                    f"still starting: {waiting_for(last) if last is not None else waiting} "
                    f"({time.monotonic() - since:.0f} s so far)"
                )
                said = time.monotonic()
            self._status_changed.wait(0.05)  # a status, or a look at the rig's log
            self._status_changed.clear()
        seen = f"its last status: {last.state}" if last is not None else "no status from it"
        raise DemoError(f"the rig was not RUNNING within {limit:.0f} s of its start ({seen})")

    def _wait_until(self, end: float) -> None:
        """Let the rig run (the current turn) until monotonic time `end`, checking that it lives."""
        while (left := end - time.monotonic()) > 0 and not self._faulted():
            self._check_rig()
            threading.Event().wait(min(0.1, left))

    def _wait_synchronization(self, kind: str, first_chunk: int, latest: float) -> bool:
        """Until the turn whose telemetry starts at `self.chunks[first_chunk]` holds a completed synchronization,
        at most until monotonic time `latest` (the time a slow profile takes is the later turns' to give).
        True when it holds one."""
        import numpy as np

        from author.demo_compare import rig_synchronizations

        while time.monotonic() < latest and not self._faulted():
            with self.lock:
                chunks = self.chunks[first_chunk:]
            if chunks and rig_synchronizations(np.concatenate(chunks), kind, TELEMETRY_PERIOD_S):
                return True
            self._wait_until(min(latest, time.monotonic() + SYNC_CHECK_S))
        return False

    def _wait_neutral(self, first: bool = False) -> None:
        """Until the knob has just arrived in neutral (so the profile change and its crossfade come before the
        next shift), at most `NEUTRAL_WAIT_S` (the push then goes ahead: the turn's first shift may be lost).
        The `first` push goes as soon as the knob is in neutral: the hand starts there."""
        import numpy as np

        fresh = int(NEUTRAL_FRESH_S / TELEMETRY_PERIOD_S)
        end = time.monotonic() + min(NEUTRAL_WAIT_S, max(self._left() - OFFLINE_RESERVE_S, 0.0))
        while time.monotonic() < end:
            with self.lock:
                recent = np.concatenate(self.chunks[-(fresh // 20 + 2) :]) if self.chunks else None
            if recent is not None and len(recent) > NEUTRAL_HOLD_RECORDS:
                neutral = (np.abs(recent["x_m"]) < NEUTRAL_M) & (recent["gear"] == 0)
                if neutral[-NEUTRAL_HOLD_RECORDS:].all() and (first or not neutral[-fresh:].all()):
                    return
            threading.Event().wait(0.005)  # the hand moves at its own pace; poll the latest telemetry

    def _on_status(self, sample) -> None:
        from profiles import wire

        try:
            status = wire.Status.from_bytes(sample.payload)
        except wire.WireError:
            return
        if status.rig == self.args.rig_id:
            self.status = status
            self._status_changed.set()

    def _on_telemetry(self, sample) -> None:
        from profiles import wire

        try:
            batch = wire.decode_telemetry(sample.payload)
        except wire.WireError:
            return
        with self.lock:
            self.chunks.append(batch)

    def _records(self):
        import numpy as np

        from profiles import wire

        with self.lock:
            chunks = list(self.chunks)
        if not chunks:
            raise DemoError("the rig sent no telemetry")
        rec = np.concatenate(chunks)
        rec = rec[np.unique(rec["seq"], return_index=True)[1]]
        self.lost = wire.count_lost(rec["seq"])[0]
        return rec

    def _summary(self, turns: list, records, renderers: dict) -> dict:
        from author.demo_compare import compare_turns, explanation

        rig = self.rig_summary or {}
        ticks, overruns = int(rig.get("ticks", -1)), rig.get("overruns")
        missed = overruns / (ticks + overruns) if overruns is not None and ticks > 0 else None
        return {
            "profiles": compare_turns(turns, records, renderers),
            "faults": int(rig.get("faults", -1)),
            "ticks": ticks,
            "overruns": overruns,
            "missed_deadline_fraction": None if missed is None else round(missed, 6),
            "telemetry_lost": self.lost,
            "fault": rig.get("fault", ""),
            "startup": self.startup,
            "overtime_s": round(self.overtime_s, 3),
            "comparison": explanation(),
        }
