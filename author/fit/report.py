"""A fit's report as the CLI and the studio show it: the `--json` summary, the text, the overlay plot, the files.

The numbers come from `author.fit.analysis` (`analyse`); this module only lays them out.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .analysis import Analysis
from .fitting import FitResult


def summary(result: FitResult, analysis: Analysis) -> dict[str, object]:
    """The `--json` object: initial_loss, final_loss, iterations, simulations, seconds, params, plus details
    (non-finite numbers, such as the standard error of an unidentifiable parameter, as null): `search` the global
    stage that ran, `runs` how many runs of the stages it made, `run_losses` each run's final loss (null for an
    abandoned run; null for a single run)."""
    lm = result.lm

    def num(v):
        if isinstance(v, list):
            return [num(x) for x in v]
        return v if math.isfinite(v) else None

    return _clean(
        {
            "initial_loss": lm.initial_loss,
            "final_loss": lm.loss,
            "iterations": lm.iterations,
            "simulations": result.simulations,
            "seconds": result.seconds,
            "params": {
                p.name: {
                    "start": p.start,
                    "fitted": p.fitted,
                    "lower": p.lower,
                    "upper": p.upper,
                    "stderr": num(p.stderr),
                }
                for p in analysis.params
            },
            "stop_reason": lm.stop_reason,
            "interrupted": lm.interrupted,
            "residual_evaluations": lm.residual_evaluations,
            "jacobian_evaluations": lm.jacobian_evaluations,
            "secant_updates": lm.secant_updates,
            "noise_N": analysis.noise_N,
            "noise_floor_N": analysis.floor_N,
            "withheld": analysis.withheld or None,
            "warnings": analysis.warnings,
            "unidentified": analysis.unidentified,
            "out_of_reach": analysis.out_of_reach,
            "search": result.search,
            "runs": result.runs,
            "run_losses": [loss if math.isfinite(loss) else None for _, loss in lm.run_ends] or None,
            "final_stage_from": lm.final_from or None,
        }
    )


def _fmt(v, unit: str) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
    if math.isnan(v):
        return "not shown"
    return f"{v:.6g}" if math.isfinite(v) else "inf"


def _runs_text(result: FitResult) -> str:
    """The runs of the fit's stages in words: one run, or each run's final loss and which is kept."""
    ends = result.lm.run_ends
    if not ends:
        return "one run from the start"
    losses = ", ".join(f"{loss:.4g}" if math.isfinite(loss) else "abandoned" for _, loss in ends)
    k = min(range(len(ends)), key=lambda i: ends[i][1])
    which = "the start's" if k == 0 else f"run {k + 1}"
    runs = f"{len(ends)} runs (the start's first)" if len(ends) > 1 else "1 run (the start's)"
    return f"{runs} ended at loss {losses} N^2; kept: {which}"


def _noise_floor_note(analysis: Analysis) -> str:
    """The trace's own noise beside the estimated one, and which of them the intervals take."""
    if analysis.floor_N is None:
        return ""
    larger = "; the intervals take it, the larger" if analysis.floor_N > analysis.noise_N else ""
    return f" (the trace's own: {analysis.floor_N:.3g} N{larger})"


def format_text(result: FitResult, analysis: Analysis) -> str:
    """The human-readable report: loss, parameters with errors, warnings, what stays out of reach."""
    lm = result.lm
    lines = [
        f"fit of {result.problem.start.id} to {', '.join(s.target.label for s in result.problem.setups)}",
        f"  loss {lm.initial_loss:.6g} -> {lm.loss:.6g} N^2 (RMS force error {math.sqrt(lm.initial_loss):.4g} -> "
        f"{math.sqrt(lm.loss):.4g} N)",
        f"  {lm.iterations} iterations, {result.simulations} simulated shifts, {result.seconds:.1f} s; stopped: "
        f"{lm.stop_reason}",
        f"  estimated force noise {analysis.noise_N:.3g} N" + _noise_floor_note(analysis),
        "",
        f"  {'parameter':<34} {'start':>12} {'fitted':>12} {'stderr':>10} {'lower':>10} {'upper':>10}  unit",
    ]
    if lm.final_from:
        lines.insert(
            3, f"  the final stage ran from {lm.final_from}: lower on its objective than where the stages ended"
        )
    lines.insert(3, f"  search {result.search}: {_runs_text(result)}")
    for p in analysis.params:
        if isinstance(p.fitted, list):
            lines.append(f"  {p.name:<34} {'':>12} {'':>12} {'':>10} {p.lower:>10.4g} {p.upper:>10.4g}  {p.unit}")
            for k, (s, f, e) in enumerate(zip(p.start, p.fitted, p.stderr, strict=True)):
                lines.append(f"    [{k}]{'':<28} {s:>12.6g} {f:>12.6g} {_fmt(e, ''):>10} {'':>10} {'':>10}")
        else:
            lines.append(
                f"  {p.name:<34} {p.start:>12.6g} {p.fitted:>12.6g} {_fmt(p.stderr, ''):>10} "
                f"{p.lower:>10.4g} {p.upper:>10.4g}  {p.unit}"
            )
    if analysis.warnings:
        lines += ["", "warnings:"] + [f"  - {w}" for w in analysis.warnings]
    if analysis.metrics and any(analysis.metrics):
        lines += ["", f"  {'metric':<22} {'target':>10} {'start':>10} {'fit':>10}"]
        for k, entry in enumerate(analysis.metrics):
            if entry:
                lines.append(f"  {result.problem.setups[k].target.label}")
            for key, v in entry.items():
                lines.append(f"    {key:<20} {v['target']:>10.4g} {v['start']:>10.4g} {v['fit']:>10.4g}")
    if analysis.out_of_reach:
        lines += ["", "out of reach (target features the fit does not reproduce):"]
        lines += [f"  - {w}" for w in analysis.out_of_reach]
    return "\n".join(lines)


def plot_overlay(result: FitResult, fit_sims, start_sims, path: str | Path) -> None:
    """PNG: per target, knob force over time and over knob travel: target, start and fit (first tooth phase)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    setups = result.problem.setups
    fig, axes = plt.subplots(
        len(setups),
        2,
        figsize=(12, 4 * len(setups)),
        squeeze=False,
        constrained_layout=True,
        gridspec_kw={"width_ratios": (3, 2)},
    )
    for k, setup in enumerate(setups):
        ax_t, ax_x = axes[k]
        t_fit = setup.sim.dt * np.arange(setup.n_steps) * 1e3
        tc = setup.columns
        ax_t.plot(tc["time_s"] * 1e3, tc["force"][0], "--", color="k", label="target")
        ax_x.plot(tc["x"][0] * 1e3, tc["force"][0], "--", color="k", label="target")
        if start_sims is not None:
            ax_t.plot(t_fit, start_sims[k][0]["force"][0], color="0.6", lw=1, label="start")
            ax_x.plot(start_sims[k][0]["x"][0] * 1e3, start_sims[k][0]["force"][0], color="0.6", lw=1, label="start")
        ax_t.plot(t_fit, fit_sims[k][0]["force"][0], color="C3", label="fit")
        ax_x.plot(fit_sims[k][0]["x"][0] * 1e3, fit_sims[k][0]["force"][0], color="C3", label="fit")
        ax_t.set_xlabel("time [ms]")
        ax_x.set_xlabel("knob travel [mm]")
        for ax in (ax_t, ax_x):
            ax.set_ylabel("knob force [N]")
            ax.grid(alpha=0.3)
            ax.legend(loc="best", fontsize=8)
        ax_t.set_title(f"{setup.target.label}: force over time")
        ax_x.set_title("force over travel")
    fig.suptitle(f"fit of {result.problem.start.id}: loss {result.lm.initial_loss:.4g} -> {result.lm.loss:.4g} N^2")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_report(directory: str | Path, result: FitResult, analysis: Analysis, fit_sims, start_sims) -> list[Path]:
    """Write `report.txt`, `report.json` (with the correlation matrix), `loss_history.csv`, `overlay.png`."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    text = out / "report.txt"
    text.write_text(format_text(result, analysis) + "\n")
    data = summary(result, analysis)
    corr = np.where(np.isfinite(analysis.correlation), analysis.correlation, 0.0)
    data["correlation"] = {"labels": analysis.labels, "matrix": corr.tolist()}
    data["metrics"] = analysis.metrics
    data["loss_history"] = [{"iteration": i, "loss": loss, "damping": lam} for i, loss, lam in result.lm.history]
    data["param_table"] = [asdict(p) for p in analysis.params]
    report = out / "report.json"
    report.write_text(json.dumps(_clean(data), indent=2) + "\n")
    history = out / "loss_history.csv"
    with history.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", "loss_N2", "damping"])
        w.writerow([0, result.lm.initial_loss, ""])
        w.writerows(result.lm.history)
    plot = out / "overlay.png"
    plot_overlay(result, fit_sims, start_sims, plot)
    return [text, report, history, plot]


def _clean(v):
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
