"""Benchmark comparison: one benchmark script of two checkouts, interleaved in rounds; prints one JSON object.

`python tests/benchmarks/compare.py --base DIR [--new DIR] [--rounds 8] SCRIPT [-- SCRIPT-ARGS...]`

Each round runs `SCRIPT` (a file name in `tests/benchmarks/`, e.g. `render.py`) of the base checkout and of the
new one, each in its own subprocess with its checkout first on `PYTHONPATH` and as working directory, so each
runs its own code with its own version of the script; even rounds start with the base, odd rounds with the new
(base, new, new, base, ...), so neither side always follows the other. On a shared machine the two sides see
the same spells of load, and the ratio new / base of one round cancels what the spell does to both.

The output, per numeric leaf of the script's JSON (nested keys joined with `.`, list items by index; booleans
and keys that either side lacks are left out): `median_ratio` (the median over the rounds of new / base),
`ratio_spread` (`[min, max]` of the rounds' ratios), `ratio_iqr` (`[25th, 75th]` percentile) and the medians of
both sides' values. Whether a ratio above 1 is worse depends on the key (a time: worse; a rate: better).
`load_average` gives the machine's 1-minute load average before each run (`os.getloadavg`), `runs_failed`
the runs that exited non-zero or past `--timeout` (their stderr tail in `failures`); a round with a failed
run gives no ratios. `--out FILE` keeps the summary of the rounds so far after each round.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SIDES = ("base", "new")


def flatten(value: object, prefix: str = "") -> dict[str, float]:
    """The numeric leaves of a JSON value as `{dotted.key: float}`; booleans, strings and nulls are left out."""
    out: dict[str, float] = {}
    if isinstance(value, dict):
        for k, v in value.items():
            out.update(flatten(v, f"{prefix}{k}."))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out.update(flatten(v, f"{prefix}{i}."))
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        out[prefix[:-1]] = float(value)
    return out


def last_json(stdout: str) -> object:
    """The JSON object a benchmark printed: the whole output, or else its last line that parses."""
    try:
        return json.loads(stdout)
    except json.JSONDecodeError:
        pass
    for line in reversed(stdout.strip().splitlines()):
        try:
            return json.loads(line)
        except json.JSONDecodeError:
            continue
    raise ValueError("no JSON object in the benchmark's output")


def run_side(checkout: Path, script: str, args: list[str], timeout_s: float) -> tuple[dict[str, float] | None, str]:
    """One run of `checkout`'s `tests/benchmarks/<script>`: its flattened JSON (None when it failed) and a note."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(checkout), *filter(None, [env.get("PYTHONPATH")])])
    cmd = [sys.executable, str(checkout / "tests" / "benchmarks" / script), *args]
    try:
        proc = subprocess.run(cmd, cwd=checkout, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return None, f"timed out after {timeout_s:g} s"
    if proc.returncode != 0:
        return None, f"exit {proc.returncode}: {proc.stderr.strip()[-600:]}"
    try:
        return flatten(last_json(proc.stdout)), ""
    except ValueError as exc:
        return None, f"{exc}: {proc.stdout.strip()[-300:]}"


def _finite(x: float) -> float | None:
    """`x` as a float, None when it is not finite (JSON has no NaN)."""
    return float(x) if math.isfinite(x) else None


def summarise(rounds: list[dict[str, dict[str, float]]], keys: re.Pattern[str] | None) -> dict[str, dict]:
    """Per key present on both sides of every complete round: the ratios' median, spread and IQR, the values'
    medians."""
    complete = [r for r in rounds if all(r.get(s) is not None for s in SIDES)]
    if not complete:
        return {}
    common = set.intersection(*(set(r["base"]) & set(r["new"]) for r in complete))
    out: dict[str, dict] = {}
    for key in sorted(common):
        if keys is not None and not keys.search(key):
            continue
        base = np.array([r["base"][key] for r in complete])
        new = np.array([r["new"][key] for r in complete])
        entry: dict[str, object] = {"base_median": _finite(np.median(base)), "new_median": _finite(np.median(new))}
        if np.all(base != 0.0) and np.all(np.isfinite(base)) and np.all(np.isfinite(new)):
            ratio = new / base
            entry["median_ratio"] = float(np.median(ratio))
            entry["ratio_spread"] = [float(ratio.min()), float(ratio.max())]
            entry["ratio_iqr"] = [float(np.percentile(ratio, 25)), float(np.percentile(ratio, 75))]
        out[key] = entry
    return out


def load_summary(loads: dict[str, list[float]]) -> dict[str, object]:
    """The 1-minute load averages before each run: their median, least and greatest, and each side's list."""
    every = loads["base"] + loads["new"]
    return {
        "median": float(np.median(every)),
        "min": min(every),
        "max": max(every),
        **{side: [round(v, 2) for v in loads[side]] for side in SIDES},
    }


def to_json(out: dict[str, object]) -> str:
    """`out` as JSON with one line per top-level entry and per key of `keys`, for reading by eye."""
    lines = []
    for name, value in out.items():
        if name == "keys" and value:
            rows = [f"  {json.dumps(k)}: {json.dumps(v, allow_nan=False)}" for k, v in value.items()]
            lines.append(' "keys": {\n' + ",\n".join(rows) + "\n }")
        else:
            lines.append(f" {json.dumps(name)}: {json.dumps(value, allow_nan=False)}")
    return "{\n" + ",\n".join(lines) + "\n}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--base", required=True, type=Path, help="the base checkout (repository root)")
    parser.add_argument("--new", type=Path, default=HERE.parents[1], help="the new checkout (default: this one)")
    parser.add_argument("--rounds", type=int, default=8, help="rounds of one base and one new run")
    parser.add_argument("--timeout", type=float, default=600.0, metavar="S", help="seconds before a run is stopped")
    parser.add_argument("--keys", default=None, metavar="REGEX", help="report only the keys this regex finds")
    parser.add_argument(
        "--out", type=Path, default=None, metavar="FILE", help="also write the summary so far here after every round"
    )
    parser.add_argument("script", help="a benchmark in tests/benchmarks/, e.g. render.py")
    parser.add_argument("script_args", nargs=argparse.REMAINDER, help="after --: the benchmark's own options")
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error(f"--rounds {args.rounds}: must be at least 1")
    script_args = args.script_args[1:] if args.script_args[:1] == ["--"] else args.script_args
    checkouts = {"base": args.base.resolve(), "new": args.new.resolve()}
    for side, path in checkouts.items():
        if not (path / "tests" / "benchmarks" / args.script).is_file():
            parser.error(f"--{side} {path}: has no tests/benchmarks/{args.script}")
    try:
        keys = re.compile(args.keys) if args.keys else None
    except re.error as exc:
        parser.error(f"--keys {args.keys!r}: {exc}")

    rounds: list[dict[str, dict[str, float] | None]] = []
    loads: dict[str, list[float]] = {s: [] for s in SIDES}
    failures: list[dict[str, object]] = []
    started = time.perf_counter()
    for i in range(args.rounds):
        order = SIDES if i % 2 == 0 else SIDES[::-1]
        result: dict[str, dict[str, float] | None] = {}
        for side in order:
            loads[side].append(os.getloadavg()[0])
            values, note = run_side(checkouts[side], args.script, script_args, args.timeout)
            result[side] = values
            if values is None:
                failures.append({"round": i, "side": side, "why": note})
            print(f"round {i + 1}/{args.rounds} {side}: {'ok' if values is not None else note}", file=sys.stderr)
        rounds.append(result)
        text = to_json(
            {
                "script": args.script,
                "script_args": script_args,
                "base": str(checkouts["base"]),
                "new": str(checkouts["new"]),
                "rounds": len(rounds),
                "order": "base first in even rounds, new first in odd rounds",
                "wall_s": round(time.perf_counter() - started, 1),
                "load_average": load_summary(loads),
                "runs_failed": len(failures),
                "failures": failures,
                "keys": summarise(rounds, keys),
            }
        )
        if args.out is not None:
            args.out.write_text(text + "\n")
    print(text)
    return 0 if len(failures) < 2 * args.rounds else 1


if __name__ == "__main__":
    raise SystemExit(main())
