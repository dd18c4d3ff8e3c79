"""`shiftfeel demo`: a virtual rig, library profiles felt in turn over Zenoh, rig metrics against the model.

It starts the edge runtime as its own process (`shiftfeel rig --virtual`, with the scripted driver hand shifting
N-1-N-2-... and a Zenoh side listening on a free port on 127.0.0.1), then, as an author over Zenoh only, pushes
the profiles one after the other (an A/B presentation; each push waits until the knob is in neutral), records
the rig's telemetry during each turn, and prints per profile the synchronization metrics measured on the rig
(load cell) next to the offline prediction (the same model run on the recorded knob motion,
`author.demo_compare`). Each push is timed for the moment the knob arrives in neutral, so the rig's crossfade is
over before the next shift begins. Each turn takes its share of the time left and, where the rig has not
completed a synchronization in it by then (a heavy knob, a slow hand on a loaded machine), goes on until it has,
as long as every later turn keeps `MIN_TURN_S`. Kinds should alternate (physical, behavioural, ...): a profile
of another kind starts the model from its initial state, which makes the replay like for like.

`--seconds N` is the time of the presentation, from the moment the rig runs and the offline renderers are
compiled (the start-up before it took 10-50 s on two cores and is bounded by its own timeout); `--json`
prints `{"profiles": [{"name", "rig_metrics", "offline_metrics", "max_rel_error"}], "faults", "ticks"}`.
Exit status: 0, 3 when the rig faulted or a profile was not acknowledged, 1 or 2 for bad input.
"""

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

DEFAULT_PROFILES = ("fwd-midsize", "crisp-sport", "rwd-sports", "soft-comfort")
WARM_UP_PROFILE = "presentation-demo"  # the rig starts on it; the first demo profile is of the other kind
DEFAULT_SECONDS = 60.0
RIG_START_TIMEOUT_S = 120.0
MIN_TURN_S = 3.0  # a turn must hold at least one shift from neutral (the hand takes about 1.5 s per step)
OFFLINE_RESERVE_S = 15.0  # the replay of every turn and the rig's shutdown
NEUTRAL_M = 0.002
NEUTRAL_HOLD_RECORDS = 20  # the knob in neutral for 20 ms: it has arrived
NEUTRAL_FRESH_S = 0.15  # ... and was out of neutral this recently: it has just arrived
NEUTRAL_WAIT_S = 4.0  # longer than a gear-neutral-gear cycle of the hand
SYNC_CHECK_S = 0.2  # a turn without a synchronization yet is extended in steps of this
STOP_TIMEOUT_S = 15.0
DRIVER_FORCE_N = 100.0  # a determined hand: every library synchronizer releases below it
TELEMETRY_PERIOD_S = 1e-3


class DemoError(Exception):
    """Raised inside the demo; turned into a `UserError` with the rig's last words."""


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> None:
    p = subparsers.add_parser(
        name,
        help="virtual rig, profiles felt in turn over Zenoh, rig metrics against the offline model",
        description=__doc__.replace("`", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seconds", type=float, default=DEFAULT_SECONDS, metavar="N",
                   help=f"time of the presentation after the rig's start-up, s (default {DEFAULT_SECONDS:g})")  # fmt: skip
    p.add_argument("--profiles", default=",".join(DEFAULT_PROFILES), metavar="A,B,...",
                   help=f"library names or files, in order (default {','.join(DEFAULT_PROFILES)})")  # fmt: skip
    p.add_argument("--rig-id", default="demo", metavar="ID", help="id of the demo rig (default demo)")
    p.add_argument("--port", type=int, metavar="P", help="Zenoh port on 127.0.0.1 (default: a free one)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _driver_sequence(seconds: float) -> str:
    """N-1-N-2-... long enough for `seconds` (the hand takes at least 0.5 s per step)."""
    steps = ["N"]
    while len(steps) < 2 * seconds + 4:
        steps += ["1", "N", "2", "N"]
    return "-".join(steps)


def run(args: argparse.Namespace) -> int:
    from profiles import UserError, resolve_profile, wire

    if not (math.isfinite(args.seconds) and args.seconds > 0):
        raise UserError(f"--seconds {args.seconds}: must be a positive number of seconds")
    wire.check_rig_id(args.rig_id)
    names = [n.strip() for n in args.profiles.split(",") if n.strip()]
    if not names:
        raise UserError("--profiles: give at least one profile, like fwd-midsize,crisp-sport")
    profiles = [resolve_profile(n) for n in names]
    need = OFFLINE_RESERVE_S + MIN_TURN_S * len(profiles)
    if args.seconds < need:
        raise UserError(f"--seconds {args.seconds:g}: {len(profiles)} profiles need at least {need:g} s "
                        f"({MIN_TURN_S:g} s each and {OFFLINE_RESERVE_S:g} s for the replay and the rig's stop)")  # fmt: skip
    if args.port is not None and not 1 <= args.port <= 65535:
        raise UserError(f"--port {args.port}: must be 1-65535")
    port = args.port or _free_port()
    demo = _Demo(args, profiles, port)

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt  # the same clean-up as Ctrl-C

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        summary = demo.run()
    except DemoError as e:
        raise UserError(f"demo: {e}{demo.rig_tail()}") from None
    finally:
        demo.close()
        signal.signal(signal.SIGTERM, old)
    if args.json:
        print(json.dumps(summary))
    else:
        print(_text(summary))
    ok = summary["faults"] == 0 and all(p["acknowledged"] for p in summary["profiles"])
    return 0 if ok else 3


class _Demo:
    def __init__(self, args: argparse.Namespace, profiles: list, port: int):
        self.args = args
        self.profiles = profiles
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.deadline = math.inf  # the end of the presentation, set once the rig runs (`run`)
        self.proc: subprocess.Popen | None = None
        self.session = None
        self.client = None
        self.sub = None
        self.chunks: list = []
        self.lock = threading.Lock()
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 (the rig's output; closed with the process)
        self._stdout = tempfile.TemporaryFile()  # noqa: SIM115
        self.rig_summary: dict | None = None

    # ------------------------------------------------------------------ processes

    def _start_rig(self) -> None:
        bound = RIG_START_TIMEOUT_S + self.args.seconds  # the rig's own stop, should this process not stop it
        cmd = [sys.executable, "-m", "author.cli", "rig", "--virtual", "--driver", _driver_sequence(bound),
               "--profile", WARM_UP_PROFILE, "--rig-id", self.args.rig_id, "--listen", self.endpoint,
               "--driver-force", f"{DRIVER_FORCE_N:g}", "--duration", f"{bound:g}", "--json"]  # fmt: skip
        root = Path(__file__).resolve().parents[2]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")]))}
        self.proc = subprocess.Popen(cmd, cwd=root, env=env, stdout=self._stdout, stderr=self._stderr,
                                     stdin=subprocess.DEVNULL)  # fmt: skip

    def close(self) -> None:
        """Stop the subscriber, the session and the rig process (SIGTERM, bounded wait, then SIGKILL)."""
        if self.sub is not None:
            with contextlib.suppress(Exception):
                self.sub.undeclare()
            self.sub = None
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

    def rig_tail(self) -> str:
        self._stderr.seek(0)
        lines = [ln for ln in self._stderr.read().decode(errors="replace").splitlines() if ln.strip()]
        tail = [ln for ln in lines if ln.startswith(("error", "ERROR", "WARNING")) or "rig state" in ln][-4:]
        return "".join(f"\n  rig: {ln}" for ln in tail)

    def _left(self) -> float:
        return self.deadline - time.monotonic()

    def _check_rig(self) -> None:
        if self.proc is not None and self.proc.poll() is not None:
            raise DemoError(f"the rig process ended with exit status {self.proc.returncode}")

    # ------------------------------------------------------------------ the run

    def run(self) -> dict:
        from author.rig_client import RigClient
        from profiles import wire

        self._start_rig()
        cfg = wire.zenoh_config(connect=[self.endpoint])
        self.session = wire.open_session(cfg)
        self.client = RigClient(self.session, wire.DEFAULT_PREFIX, endpoints=[self.endpoint])
        self.sub = self.session.declare_subscriber(wire.Keys(self.args.rig_id).telemetry, self._on_telemetry)
        self._wait_running()
        renderers = self._compile_renderers()  # after the rig's: no race for the CPU, and its compilations cached
        self.deadline = time.monotonic() + self.args.seconds
        turn_s = (self._left() - OFFLINE_RESERVE_S) / len(self.profiles)  # at least MIN_TURN_S: checked in run()
        end = time.monotonic() + len(self.profiles) * turn_s
        turns = []
        for i, profile in enumerate(self.profiles):
            self._wait_neutral()
            first_chunk = len(self.chunks)
            sent = time.perf_counter()
            result = self.client.push(profile, self.args.rig_id, timeout_s=2.0)
            ack = next((r for r in result.replies if r.rig == self.args.rig_id), None)
            acknowledged = ack is not None and ack.ok
            if not acknowledged:
                raise DemoError(f"{profile.id}: {ack if ack is not None else 'no answer from the rig'}")
            turns.append((profile, sent, time.perf_counter() - sent))
            later = len(self.profiles) - 1 - i
            self._wait_until(time.monotonic() + (end - time.monotonic()) / (later + 1))
            self._wait_synchronization(profile.kind, first_chunk, end - later * MIN_TURN_S)
        self.close()
        records = self._records()
        return self._summary(turns, records, renderers)

    def _compile_renderers(self) -> dict:
        from physics.render import Renderer

        out = {}
        for p in self.profiles:
            if p.kind not in out:
                r = out[p.kind] = Renderer(p.kind, TELEMETRY_PERIOD_S)
                r.warm_up(p)
        return out

    def _wait_running(self) -> None:
        limit = RIG_START_TIMEOUT_S
        end = time.monotonic() + limit
        last = None
        while time.monotonic() < end:
            self._check_rig()
            got = self.client.wait_status([self.args.rig_id], lambda s: True, 0.5).get(self.args.rig_id)
            if got is not None and got.state == "RUNNING":
                return
            last = got or last
        seen = f"its last status: {last.state}" if last is not None else "no status from it"
        raise DemoError(f"the rig was not RUNNING within {limit:.0f} s of its start ({seen})")

    def _wait_until(self, end: float) -> None:
        """Let the rig run (the current turn) until monotonic time `end`, checking that it lives."""
        while (left := end - time.monotonic()) > 0:
            self._check_rig()
            threading.Event().wait(min(0.1, left))

    def _wait_synchronization(self, kind: str, first_chunk: int, latest: float) -> None:
        """Until the turn whose telemetry starts at `self.chunks[first_chunk]` holds a completed synchronization,
        at most until monotonic time `latest` (the time a slow profile takes is the later turns' to give)."""
        import numpy as np

        from author.demo_compare import rig_synchronizations

        while time.monotonic() < latest:
            with self.lock:
                chunks = self.chunks[first_chunk:]
            if chunks and rig_synchronizations(np.concatenate(chunks), kind):
                return
            self._wait_until(min(latest, time.monotonic() + SYNC_CHECK_S))

    def _wait_neutral(self) -> None:
        """Until the knob has just arrived in neutral (so the profile change and its crossfade come before the
        next shift), at most `NEUTRAL_WAIT_S` (the push then goes ahead: the turn's first shift may be lost)."""
        import numpy as np

        fresh = int(NEUTRAL_FRESH_S / TELEMETRY_PERIOD_S)
        end = time.monotonic() + min(NEUTRAL_WAIT_S, max(self._left() - OFFLINE_RESERVE_S, 0.0))
        while time.monotonic() < end:
            with self.lock:
                recent = np.concatenate(self.chunks[-(fresh // 20 + 2) :]) if self.chunks else None
            if recent is not None and len(recent) > NEUTRAL_HOLD_RECORDS:
                neutral = (np.abs(recent["x_m"]) < NEUTRAL_M) & (recent["gear"] == 0)
                if neutral[-NEUTRAL_HOLD_RECORDS:].all() and not neutral[-fresh:].all():
                    return
            threading.Event().wait(0.005)  # the hand moves at its own pace; poll the latest telemetry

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
        import numpy as np

        from author.demo_compare import activation_index, compare
        from profiles import wire

        running = wire.RIG_STATES.index("RUNNING")
        out = []
        for i, (profile, sent, ack_s) in enumerate(turns):
            stop = turns[i + 1][1] if i + 1 < len(turns) else np.inf
            after = records[(records["time_s"] >= sent) & (records["time_s"] < stop)]
            stopped = np.flatnonzero(after["state"] != running)  # the rig's shutdown ends the last turn
            after = after[: stopped[0]] if len(stopped) else after
            start = activation_index(after, profile.kind)
            entry = {"name": profile.id, "kind": profile.kind, "acknowledged": True, "ack_ms": round(ack_s * 1e3, 2)}
            if start is None:
                entry.update({"rig_metrics": {}, "offline_metrics": {}, "max_rel_error": None})
            else:
                entry.update(compare(renderers[profile.kind], profile, after[start:]))
                entry["activation_ms"] = round((float(after["time_s"][start]) - sent) * 1e3, 2)
            out.append(entry)
        rig = self.rig_summary or {}
        return {"profiles": out, "faults": int(rig.get("faults", -1)), "ticks": int(rig.get("ticks", -1)),
                "overruns": rig.get("overruns"), "telemetry_lost": self.lost, "fault": rig.get("fault", "")}  # fmt: skip


def _text(s: dict) -> str:
    from author.demo_compare import REPORTED_METRICS

    lines = []
    for p in s["profiles"]:
        err = p["max_rel_error"]
        unpaired = p.get("unpaired", {})
        lines.append(f"{p['name']} ({p['kind']}): ack {p['ack_ms']:.1f} ms, "
                     f"max relative error {'-' if err is None else f'{100 * err:.1f} %'} over "
                     f"{p['rig_metrics'].get('syncs', 0)} synchronizations"
                     + (f" (unpaired: {unpaired['rig']} on the rig, {unpaired['offline']} offline)"
                        if unpaired.get("rig") or unpaired.get("offline") else ""))  # fmt: skip
        for k in REPORTED_METRICS:
            rig, off = p["rig_metrics"].get(k), p["offline_metrics"].get(k)
            lines.append(f"  {k:<20} rig {_num(rig):>10}   offline {_num(off):>10}")
    lines.append(f"rig: {s['ticks']} ticks, {s['overruns']} missed deadlines, {s['faults']} faults"
                 + (f" ({s['fault']})" if s["fault"] else "") + f", telemetry lost {s['telemetry_lost']}")  # fmt: skip
    return "\n".join(lines)


def _num(v: object) -> str:
    return f"{v:.4g}" if isinstance(v, float) and math.isfinite(v) else "-"
