"""Push-to-active latency over Zenoh on loopback: a virtual rig process, an author session, JSON out.

`python tests/benchmarks/push.py [--samples N]` prints
`{"params_ms": {"p50", "p99"}, "profile_ms": {"p50", "p99"}, ...}`. Goal: p50 under 20 ms.

- `profile_ms`: query sent until the first loop tick that renders the new profile, exact: profiles of the
  two kinds (both compiled at the rig's start) alternate, and the first telemetry record of the new kind
  (a physical one carries `sleeve_m`, a behavioural one NaN) has the tick's time. Author and rig run on one
  machine, and the rig's tick time is the same monotonic clock as `time.perf_counter` here.
- `params_ms`: query sent until the rig's ack arrives. The rig acknowledges only after the loop's status
  shows the change applied, and the loop applies a mailbox message in the tick that first renders it, so
  this is an upper bound of push-to-active (a parameter change leaves no marker in the telemetry).
- `profile_ack_ms`: the same ack round trip for the profile pushes, for comparison with `params_ms`.

Pushes are spaced by more than the rig's crossfade (a message that arrives during one waits for its end).
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from author.demo_rig import free_port  # noqa: E402
from author.rig_client import RigClient  # noqa: E402
from profiles import resolve_profile, wire  # noqa: E402

SPACING_S = 0.35
RIG_ID = "bench"


def _pct(values: list[float]) -> dict[str, float]:
    a = np.asarray(values)
    return {"p50": round(float(np.percentile(a, 50)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "n": len(a)}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=40, help="pushes of each kind of change (default 40)")
    args = ap.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    err = tempfile.TemporaryFile()  # noqa: SIM115 (the rig's stderr, for a failed start)
    cmd = [
        sys.executable,
        "-m",
        "author.cli",
        "rig",
        "--virtual",
        "--profile",
        "fwd-midsize",
        "--rig-id",
        RIG_ID,
        "--listen",
        endpoint,
        "--duration",
        "300",
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err, stdin=subprocess.DEVNULL)
    session = wire.open_session(wire.zenoh_config(connect=[endpoint]))
    records: list[np.ndarray] = []
    lock = threading.Lock()

    def on_telemetry(sample) -> None:
        batch = wire.decode_telemetry(sample.payload)
        with lock:
            records.append(batch)

    sub = session.declare_subscriber(wire.Keys(RIG_ID).telemetry, on_telemetry)
    try:
        client = RigClient(session, endpoints=[endpoint])
        deadline = time.monotonic() + 120.0
        while not client.wait_status([RIG_ID], lambda s: s.state == "RUNNING", 0.5):
            if proc.poll() is not None or time.monotonic() > deadline:
                err.seek(0)
                print(err.read().decode(errors="replace")[-2000:], file=sys.stderr)
                return 1
        physical, behavioural = resolve_profile("fwd-midsize"), resolve_profile("presentation-demo")
        pause = threading.Event()
        profile_sends: list[tuple[float, str]] = []
        profile_ack, params_ack = [], []
        for i in range(args.samples):
            profile = behavioural if i % 2 == 0 else physical
            t0 = time.perf_counter()
            result = client.push(profile, RIG_ID, timeout_s=2.0)
            profile_ack.append((time.perf_counter() - t0) * 1e3)
            if result.exit_code != 0:
                raise SystemExit(f"push refused: {[str(r) for r in result.replies]}")
            profile_sends.append((t0, profile.kind))
            pause.wait(SPACING_S)  # longer than the crossfade
        for i in range(args.samples):
            t0 = time.perf_counter()
            result = client.set_params(RIG_ID, {"limits.max_force": 240.0 if i % 2 == 0 else 250.0}, timeout_s=2.0)
            params_ack.append((time.perf_counter() - t0) * 1e3)
            if result.exit_code != 0:
                raise SystemExit(f"params refused: {[str(r) for r in result.replies]}")
            pause.wait(SPACING_S)
        pause.wait(0.1)  # the last telemetry batch (published every 20 ms)
        with lock:
            rec = np.concatenate(records)
        rec = rec[np.argsort(rec["time_s"])]
        is_physical = np.isfinite(rec["sleeve_m"])
        active = []
        for t0, kind in profile_sends:
            later = rec["time_s"] >= t0
            hit = np.flatnonzero(later & (is_physical if kind == "physical" else ~is_physical))
            if len(hit):
                active.append((float(rec["time_s"][hit[0]]) - t0) * 1e3)
        out = {"params_ms": _pct(params_ack), "profile_ms": _pct(active), "profile_ack_ms": _pct(profile_ack),
               "method": {"profile_ms": "query sent -> first tick of the new profile (telemetry)",
                          "params_ms": "query sent -> ack (after the loop applied it: an upper bound)"},
               "goal_p50_ms": 20.0}  # fmt: skip
        print(json.dumps(out))
        return 0
    finally:
        sub.undeclare()
        session.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)


if __name__ == "__main__":
    sys.exit(main())
