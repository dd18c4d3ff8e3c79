"""Start-up of `shiftfeel demo`: seconds from the command to the rig RUNNING and to the first acknowledged push.

Runs the demo as a user does (`python -m author.cli demo`, one profile), cold (an empty compilation cache in a
fresh folder) then warm (the same folder again), `--rounds` times each, reads the stages the demo prints with
their times, and stops it (SIGINT, as Ctrl-C) once the first push is acknowledged. Every stage's time is in
the output, so the JSON shows where the start-up goes. The machine is shared: beside the demo's figures it
measures, in the same run, the time a bare `python -c "import jax"` takes (the floor every JAX process pays)
and gives the start-up as a ratio to it.

    python tests/benchmarks/startup.py [--rounds 1] [--baseline DIR] [--warm-only]

`--baseline DIR` (another checkout, e.g. `git worktree add --detach DIR main`) runs the same starts from DIR
too, alternating with this tree in each round on one compilation cache, and gives this tree's figures as
ratios to the baseline's (the machine's load changes between rounds, never within a pair of starts).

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


def run_demo(cache: Path, timeout_s: float = 300.0, root: Path = ROOT) -> dict:
    """One demo start from checkout `root`: wall seconds (from just before the process starts) to each stage,
    RUNNING, first ack."""
    env = {**os.environ, "SHIFTFEEL_JAX_CACHE": str(cache), "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "author.cli", "demo", "--profiles", "fwd-midsize", "--seconds", "20"]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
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


def summarize(rounds: list[dict], floor: float) -> dict:
    """Medians over the rounds of one tree, with the goals met or not."""

    def med(kind: str, key: str) -> float | None:
        xs = [r[kind][key] for r in rounds if kind in r and key in r[kind]]
        return round(statistics.median(xs), 3) if xs else None

    kinds = [k for k in ("cold", "warm") if any(k in r for r in rounds)]
    out: dict = {
        k: {key: med(k, key) for key in ("rig_running_s", "first_ack_s", "ack_after_running_s")} for k in kinds
    }
    for kind in kinds:
        running = out[kind]["rig_running_s"]
        out[kind]["running_over_import_jax"] = round(running / floor, 2) if running else None
    meets = {}
    if "cold" in out:
        meets["cold_running"] = (out["cold"]["rig_running_s"] or 1e9) <= GOALS_S["cold_running"]
    meets["warm_running"] = (out["warm"]["rig_running_s"] or 1e9) <= GOALS_S["warm_running"]
    meets["ack_after_running"] = (
        max(out[k]["ack_after_running_s"] or 1e9 for k in kinds) <= GOALS_S["ack_after_running"]
    )
    out["meets"] = meets
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=1, help="cold and warm starts each (default 1)")
    ap.add_argument("--baseline", type=Path, help="another checkout to compare with, alternated in each round")
    ap.add_argument("--warm-only", action="store_true", help="fill the cache once, then time warm starts only")
    args = ap.parse_args()
    trees = {"this": ROOT} if args.baseline is None else {"baseline": args.baseline.resolve(), "this": ROOT}
    rounds: dict[str, list[dict]] = {name: [] for name in trees}
    baseline = []
    with tempfile.TemporaryDirectory(prefix="shiftfeel-startup-") as d:
        shared = Path(d) / "shared"
        if args.warm_only:
            run_demo(shared)  # fills the cache both trees load from (the same programs)
        for i in range(args.rounds):
            order = list(trees.items()) if i % 2 == 0 else list(reversed(trees.items()))
            for name, root in order:
                baseline.append(import_jax_s())
                r: dict = {}
                if args.warm_only:
                    r["warm"] = run_demo(shared, root=root)
                else:
                    cache = Path(d) / f"{name}-{i}"
                    r["cold"] = run_demo(cache, root=root)
                    r["warm"] = run_demo(cache, root=root)
                    r["cache_entries"] = len(list(cache.glob("*")))
                rounds[name].append(r)
    floor = statistics.median(baseline)
    summary: dict = {name: summarize(rs, floor) for name, rs in rounds.items()}
    if args.baseline is not None:
        this, base = summary["this"], summary["baseline"]
        summary["this_over_baseline"] = {
            kind: {
                key: round(this[kind][key] / base[kind][key], 3) if this[kind][key] and base[kind][key] else None
                for key in ("rig_running_s", "first_ack_s")
            }
            for kind in this
            if kind in ("cold", "warm")
        }
    summary.update(
        {
            "import_jax_s": floor,
            "goals_s": GOALS_S,
            "load_1min": round(os.getloadavg()[0], 2),
            "cpus": os.cpu_count(),
            "rounds": rounds,
        }
    )
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
