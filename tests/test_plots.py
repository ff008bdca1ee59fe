"""The run plots (tools/report.py run_figure, tools/hil.py legs_figure): mu on its own scale with
mu_s as a mark and the unactuated run as a reference, peaks legible, units on every axis,
legends outside the curves, six distinguishable leg differences and no empty panel."""
from __future__ import annotations

import numpy as np
import pytest

from hil.vehicle import load_scenario
from tools.config import Config
from tools.hil import legs_figure
from tools.report import fmt_mu, run_figure, unactuated_reference
from tools.simulate import simulate


@pytest.fixture(scope="module")
def wave_runs():
    cfg = Config()
    scenario = load_scenario("wave", cfg.scenario)
    return cfg, scenario, simulate(scenario, "fmpa3", cfg), simulate(scenario, "unactuated", cfg)


def test_unactuated_reference_is_the_unactuated_run(wave_runs):
    """Cross-check: the cheap reference (vehicle motion alone) against a full simulation with
    the unactuated planner."""
    cfg, scenario, run, flat = wave_runs
    ref = unactuated_reference(run.t_s, run.vehicle, cfg.model_params())
    assert np.allclose(ref["mu"], flat.contact.mu, rtol=1e-9, atol=1e-12)
    assert not np.allclose(ref["mu"], run.contact.mu, atol=1e-3)


@pytest.mark.parametrize("value, text", [(0.00041494, "0.000415"), (0.0349, "0.0349"),
                                         (0.4077, "0.408"), (float("inf"), "inf"), (None, "-")])
def test_mu_is_shown_with_three_significant_digits(value, text):
    assert fmt_mu(value) == text


def test_run_figure(wave_runs):
    import matplotlib.pyplot as plt

    cfg, scenario, run, flat = wave_runs
    cols = run.columns()
    unact = unactuated_reference(run.t_s, run.vehicle, cfg.model_params())
    fig = run_figure(cols, "fmpa3 on wave", 0.3, reference=flat.columns(), reference_label="other",
                     unactuated=unact)
    try:
        fig.canvas.draw()
        axes = fig.axes
        for ax in axes:  # every axis carries a unit
            assert "[" in ax.get_ylabel() and "]" in ax.get_ylabel(), ax.get_ylabel()
        assert axes[3].get_xlabel() == "t [s]"
        assert axes[0].get_ylabel() == "vehicle acc. [m/s^2]"
        mu_ax = next(ax for ax in axes if ax.get_ylabel().startswith("required friction"))
        assert mu_ax.get_yscale() == "log"
        low, high = mu_ax.get_ylim()
        peak = float(np.max(run.contact.mu))
        assert low < peak / 10 and high > 0.3  # the run's own scale, mu_s within it as a mark
        labels = [t.get_text() for t in mu_ax.get_legend().get_texts()]
        assert f"this run, peak {fmt_mu(peak)}" in labels
        assert any(lab.startswith("unactuated") and fmt_mu(np.max(unact["mu"])) in lab for lab in labels)
        assert any(lab.startswith("mu_s = 0.3") for lab in labels)
        renderer = fig.canvas.get_renderer()
        for ax in axes:
            legend = ax.get_legend()
            if legend is None:
                continue
            box = legend.get_window_extent(renderer)
            assert box.x0 >= ax.get_window_extent(renderer).x1 - 1, "a legend inside the plot"
    finally:
        plt.close(fig)


def test_legs_figure_six_distinguishable_differences_no_empty_panel():
    import matplotlib.pyplot as plt

    t = np.linspace(0.0, 2.0, 201)
    cols = {"t": t}
    for i in range(6):  # mirror pairs identical, as in planar motion
        wiggle = 0.001 * np.sin((i % 3 + 1) * t)
        cols[f"cmd_leg{i + 1}"] = 0.39 + wiggle
        cols[f"leg{i + 1}"] = 0.39 + wiggle + 1e-4 * np.cos((min(i, 5 - i) + 1) * t)
    fig = legs_figure(cols, "legs")
    try:
        visible = [ax for ax in fig.axes if ax.get_visible()]
        assert len(visible) == 7 and all(ax.lines for ax in visible)  # 6 legs + differences
        for ax in visible:
            assert ax.get_ylabel().endswith("[mm]")
        diff = next(ax for ax in visible if ax.get_ylabel().startswith("actual - commanded"))
        lines = [ln for ln in diff.lines if ln.get_label().startswith("leg ")]
        assert len(lines) == 6
        looks = {(ln.get_color(), str(ln.get_linestyle()), ln.get_linewidth()) for ln in lines}
        assert len(looks) == 6 and len({ln.get_color() for ln in lines}) == 6
        for a, b in ((0, 5), (1, 4), (2, 3)):  # coinciding pairs: one thick, one thin on top
            assert lines[a].get_linewidth() > 2 * lines[b].get_linewidth()
    finally:
        plt.close(fig)
