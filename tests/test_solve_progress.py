"""Progress of the offline planners' solves: the optimiser calls back, the command line shows it
(tqdm on a terminal's stderr), and the callback changes nothing in the plan."""
from __future__ import annotations

import io

import numpy as np
import pytest

from hil.vehicle import load_scenario
from tools.config import Config
from tools.simulate import SolveProgressBar, simulate


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture(scope="module")
def oca_runs():
    cfg = Config()
    scenario = load_scenario("horizontal", cfg.scenario)
    calls: list[tuple] = []
    with_cb = simulate(scenario, "oca", cfg, solve_progress=lambda *a: calls.append(a))
    without = simulate(scenario, "oca", cfg)
    return calls, with_cb, without


def test_oca_reports_each_iteration_of_each_phase(oca_runs):
    calls, run, _ = oca_runs
    phases = [c[0] for c in calls]
    assert phases[0] == "gauss-newton" and phases[-1] == "l-bfgs-b"
    assert phases == sorted(phases, key=("gauss-newton", "l-bfgs-b").index)  # one phase after the other
    for phase in ("gauss-newton", "l-bfgs-b"):
        its = [c[1] for c in calls if c[0] == phase]
        caps = {c[2] for c in calls if c[0] == phase}
        assert its == list(range(1, len(its) + 1)) and len(caps) == 1 and max(its) <= caps.pop()
    evals = [c[3] for c in calls]
    assert all(b >= a for a, b in zip(evals, evals[1:])) and evals[-1] > len(calls)
    d = run.diagnostics
    assert [c[1] for c in calls if c[0] == "gauss-newton"][-1] <= d["newton_iterations"]
    assert len([c for c in calls if c[0] == "l-bfgs-b"]) == d["lbfgsb_iterations"]


def test_the_callback_changes_nothing(oca_runs):
    _, with_cb, without = oca_runs
    assert np.array_equal(with_cb.platform.q, without.platform.q)


def test_gma_reports_slsqp_iterations():
    cfg = Config()
    scenario = load_scenario("horizontal", cfg.scenario)
    from dataclasses import replace

    small = replace(cfg, planner=replace(cfg.planner, gma=replace(cfg.planner.gma, n_sine=8,
                                                                   max_iter=15)))
    calls: list[tuple] = []
    run = simulate(scenario, "gma-sine", small, solve_progress=lambda *a: calls.append(a))
    assert calls and {c[0] for c in calls} == {"slsqp"} and {c[2] for c in calls} == {15}
    assert [c[1] for c in calls] == list(range(1, len(calls) + 1))
    # scipy's SLSQP counts the converging iteration in nit without calling back after it
    assert len(calls) in (run.diagnostics["iterations"] - 1, run.diagnostics["iterations"])


def test_bar_on_a_terminal_and_silent_elsewhere():
    tty = _Terminal()
    bar = SolveProgressBar("oca solve", stream=tty)
    for k in range(1, 4):
        bar("gauss-newton", k, 60, 10 * k)
    bar("l-bfgs-b", 1, 50, 40)
    bar.close()
    text = tty.getvalue()
    assert "oca solve: gauss-newton" in text and "3/60" in text and "30 evaluations of L" in text
    assert "oca solve: l-bfgs-b" in text
    pipe = io.StringIO()  # not a terminal: a log file, CI
    bar = SolveProgressBar("oca solve", stream=pipe)
    bar("gauss-newton", 1, 60, 4)
    bar.close()
    quiet = _Terminal()
    bar = SolveProgressBar("oca solve", enabled=False, stream=quiet)  # --quiet
    bar("gauss-newton", 1, 60, 4)
    assert pipe.getvalue() == "" and quiet.getvalue() == ""
