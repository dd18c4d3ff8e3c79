"""Start-up of `shiftfeel demo`: seconds from the command to the rig RUNNING and to the first acknowledged push.

Runs the demo as a user does (`python -m author.cli demo`, one profile), cold (an empty compilation cache in a
fresh folder) then warm (the same folder again), `--rounds` times each, reads the stages the demo prints with
their times, and stops it (SIGINT, as Ctrl-C) once the first push is acknowledged. Every stage's time is in
the output, so the JSON shows where the start-up goes. The machine is shared: beside the demo's figures it
measures, in the same run, the time a bare `python -c "import jax"` takes (the floor every JAX process pays)
and gives the start-up as a ratio to it.

    python tests/benchmarks/startup.py [--rounds 1]

Goals on the 2-core development machine: cold <= 30 s, warm <= 10 s to RUNNING; the first push acknowledged
<= 0.2 s after the rig runs.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
STAGE = re.compile(r"^\[\s*([0-9.]+) s\] (.*)$")
GOALS_S = {"cold_running": 30.0, "warm_running": 10.0, "ack_after_running": 0.2}


def run_demo(cache: Path, timeout_s: float = 300.0) -> dict:
    """One demo start: wall seconds (from just before the process starts) to each stage, RUNNING, first ack."""
    env = {**os.environ, "SHIFTFEEL_JAX_CACHE": str(cache), "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "author.cli", "demo", "--profiles", "fwd-midsize", "--seconds", "20"]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    lines: queue.Queue = queue.Queue()

    def read() -> None:  # each line timed as it arrives (a blocking reader: no line waits in a buffer)
        for line in proc.stdout:
            lines.put((round(time.monotonic() - t0, 3), line))
        lines.put((None, ""))

    threading.Thread(target=read, daemon=True).start()
    stages: list[tuple[float, str]] = []
    out: dict = {}
    try:
        while time.monotonic() - t0 < timeout_s and "first_ack_s" not in out:
            try:
                now, line = lines.get(timeout=1.0)
            except queue.Empty:
                continue
            if now is None:
                break
            m = STAGE.match(line.strip())
            if not m:
                continue
            stages.append((now, m.group(2)[:90]))
            if "the rig is RUNNING" in line:
                out["rig_running_s"] = now
            elif "acknowledged in" in line:
                out["first_ack_s"] = now
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10.0)
    if "first_ack_s" in out and "rig_running_s" in out:
        out["ack_after_running_s"] = round(out["first_ack_s"] - out["rig_running_s"], 3)
    out["stages"] = stages
    return out


def import_jax_s() -> float:
    t = time.monotonic()
    subprocess.run([sys.executable, "-c", "import jax"], check=True, cwd=ROOT)
    return round(time.monotonic() - t, 3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=1, help="cold and warm starts each (default 1)")
    args = ap.parse_args()
    rounds = []
    baseline = []
    for _ in range(args.rounds):
        with tempfile.TemporaryDirectory(prefix="shiftfeel-startup-") as d:
            cache = Path(d) / "jax"
            baseline.append(import_jax_s())
            cold = run_demo(cache)
            warm = run_demo(cache)
            baseline.append(import_jax_s())
            rounds.append({"cold": cold, "warm": warm, "cache_entries": len(list(cache.glob("*")))})

    def med(kind: str, key: str) -> float | None:
        xs = [r[kind][key] for r in rounds if key in r[kind]]
        return round(statistics.median(xs), 3) if xs else None

    floor = statistics.median(baseline)
    summary = {
        "cold": {k: med("cold", k) for k in ("rig_running_s", "first_ack_s", "ack_after_running_s")},
        "warm": {k: med("warm", k) for k in ("rig_running_s", "first_ack_s", "ack_after_running_s")},
        "import_jax_s": floor,
        "goals_s": GOALS_S,
        "load_1min": round(os.getloadavg()[0], 2),
        "cpus": os.cpu_count(),
    }
    for kind in ("cold", "warm"):
        running = summary[kind]["rig_running_s"]
        summary[kind]["running_over_import_jax"] = round(running / floor, 2) if running else None
    summary["meets"] = {
        "cold_running": (summary["cold"]["rig_running_s"] or 1e9) <= GOALS_S["cold_running"],
        "warm_running": (summary["warm"]["rig_running_s"] or 1e9) <= GOALS_S["warm_running"],
        "ack_after_running": max(summary[k]["ack_after_running_s"] or 1e9 for k in ("cold", "warm"))
        <= GOALS_S["ack_after_running"],
    }
    summary["rounds"] = rounds
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
