"""The benchmarks' shared step timer (benchmarks/bench_mpc.py ``time_steps``), which
bench_mpc and bench_planners wrap around a planner run by tools.simulate's ideal loop."""
import importlib.util
from pathlib import Path

import numpy as np

from firmware_py.planners import make_planner
from hil.vehicle import load_scenario
from tools.config import load_config
from tools.simulate import run_simulation


def _bench_mpc():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_mpc.py"
    spec = importlib.util.spec_from_file_location("bench_mpc", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_time_steps_times_every_step_and_leaves_the_run_unchanged():
    cfg = load_config()
    scenario = load_scenario("horizontal", cfg.scenario)
    make = lambda: make_planner("fmpa3", cfg.planner, cfg.model_params(), cfg.cost, cfg.platform.limits)  # noqa: E731
    plain, timed = make(), make()
    wall, cpu = _bench_mpc().time_steps(timed)
    a, b = run_simulation(scenario, plain, cfg), run_simulation(scenario, timed, cfg)
    assert len(wall) == len(cpu) == a.t_s.size
    assert min(wall) > 0.0 and min(cpu) >= 0.0
    for x, y in ((a.platform.q, b.platform.q), (a.platform.qd, b.platform.qd), (a.platform.qdd, b.platform.qdd)):
        assert np.array_equal(x, y)
    assert plain.diagnostics().get("fmpa_evaluations_max") == timed.diagnostics().get("fmpa_evaluations_max")
