"""``aac reproduce``: the paper's comparisons (Figs. 9 and 10) and a results table.

Every planner runs on both scenarios with ideal sensing and actuation (``aac simulate``'s model);
figure9.png shows the 1-DOF planners on horizontal, figure10.png the 3-DOF ones on wave (required
friction over time, with theta2(t) beneath), results.md the metrics of every run.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from hil.vehicle import load_scenario

from .config import Config
from .report import fmt_mu, json_safe, staged_output, write_json
from .simulate import SimulationResult, simulate

__all__ = ["FIGURE9_PLANNERS", "FIGURE10_PLANNERS", "ALL_PLANNERS", "reproduce", "results_table"]

FIGURE9_PLANNERS = ("unactuated", "oca", "gma-sine", "gma-poly", "fmpa")
FIGURE10_PLANNERS = ("unactuated", "washout", "fmpa3")
ALL_PLANNERS = ("unactuated", "washout", "oca", "gma-sine", "gma-poly", "fmpa", "pendulum", "fmpa3")
SCENARIOS = ("horizontal", "wave")


def _fmt(x, digits=4) -> str:
    return "inf" if x is None else f"{x:.{digits}f}"


def results_table(runs: dict[tuple[str, str], SimulationResult]) -> str:
    """Markdown: one row per (scenario, planner)."""
    lines = [
        "| scenario | planner | mu_peak | mu_rms | f_n_min [m/s^2] | n_min_min [m/s^2] | theta2_peak [deg] | stroke_peak [cm] | solve [s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (scenario, planner), r in runs.items():
        m = r.metrics
        solve = r.diagnostics.get("offline_solve_s")
        lines.append(
            f"| {scenario} | {planner} | {_fmt(m['mu_peak'])} | {_fmt(m['mu_rms'])} | {m['f_n_min']:.3f} | "
            f"{m['n_min_min']:.3f} | {np.degrees(m['theta2_peak']):.2f} | {100 * m['stroke_peak']:.2f} | "
            f"{'' if solve is None else f'{solve:.1f}'} |"
        )
    return "\n".join(lines) + "\n"


def _figure(path: Path, runs: dict[str, SimulationResult], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_mu, ax_th) = plt.subplots(2, 1, figsize=(9, 7), sharex=True, constrained_layout=True)
    styles = {"unactuated": "k--"}
    for name, r in runs.items():
        mu = np.minimum(np.where(np.isfinite(r.contact.mu), r.contact.mu, 1.0), 1.0)
        label = f"{name} (peak {fmt_mu(r.metrics['mu_peak'])})"
        ax_mu.plot(r.t_s, mu, styles.get(name, "-"), lw=1.2, label=label)
        ax_th.plot(r.t_s, np.degrees(r.platform.q[:, 2]), styles.get(name, "-"), lw=1.0, label=name)
    ax_mu.set_ylabel("required friction coefficient |F/N|")
    ax_mu.set_ylim(bottom=0)
    ax_mu.set_title(title)
    ax_mu.legend(loc="upper right")
    ax_th.set_ylabel("tray tilt theta2 [deg]")
    ax_th.set_xlabel("t [s]")
    ax_th.legend(loc="lower right")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def reproduce(out_dir: Path, config: Config, planners=ALL_PLANNERS, quiet: bool = False) -> dict:
    """Run every planner on both scenarios; write figure9.png, figure10.png, results.md, results.json."""
    runs: dict[tuple[str, str], SimulationResult] = {}
    for scenario_name in SCENARIOS:
        scenario = load_scenario(scenario_name, config.scenario)
        for planner in planners:
            started = time.perf_counter()
            runs[(scenario_name, planner)] = simulate(scenario, planner, config)
            if not quiet:
                m = runs[(scenario_name, planner)].metrics
                print(f"reproduce: {scenario_name:10s} {planner:10s} mu_peak {_fmt(m['mu_peak'])} "
                      f"({time.perf_counter() - started:.1f} s)", file=sys.stderr)
    table = results_table(runs)
    with staged_output(out_dir) as staging:
        _figure(staging / "figure9.png", {p: runs[("horizontal", p)] for p in FIGURE9_PLANNERS if ("horizontal", p) in runs},
                "Horizontal scenario, 1-DOF planners (cf. paper Fig. 9)")
        _figure(staging / "figure10.png", {p: runs[("wave", p)] for p in FIGURE10_PLANNERS if ("wave", p) in runs},
                "Wave scenario, 3-DOF planners (cf. paper Fig. 10)")
        (staging / "results.md").write_text(
            "# Results (ideal sensing and actuation, default configuration)\n\n" + table, encoding="utf-8")
        write_json(staging / "results.json", {
            f"{s}/{p}": {"metrics": r.metrics, "diagnostics": r.diagnostics} for (s, p), r in runs.items()})
    return json_safe({f"{s}/{p}": r.metrics for (s, p), r in runs.items()})
