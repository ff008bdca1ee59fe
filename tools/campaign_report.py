"""The campaign report: DIR/report.md and its figures, from DIR/runs.parquet alone.

Per planner (and the baseline): the distribution of mu_peak and of mu_peak / baseline, the share of
runs failing each threshold, the ten worst runs each with the ``aac hil`` command line that
reproduces it alone, and the sensitivity of mu_peak to each factor (binned median and the spread
between the 25th and 75th percentiles). A lift-off (mu infinite) counts as the worst value in
every statistic and is left out of the plots (the figures say how many).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["write_report", "planner_summary"]

FIGURES = ("mu_peak.png", "ratio.png", "failures.png", "sensitivity.png")


def _mu(rows) -> np.ndarray:
    return np.array([math.inf if r["mu_peak"] is None else r["mu_peak"] for r in rows if r["outcome"] == "ok"])


def _ratios(rows) -> np.ndarray:
    return np.array([r["mu_ratio"] for r in rows if r.get("mu_ratio") is not None], dtype=float)


def _fmt(x, digits=3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return f"{x:.{digits}f}"


def _pct(values: np.ndarray, q: float):
    return float(np.percentile(values, q)) if values.size else None


def planner_summary(rows: list[dict], threshold_names: list[str]) -> list[dict]:
    """One dict per planner (the baseline first): counts, mu_peak and ratio statistics, shares."""
    out = []
    roles = [("baseline", r) for r in _ordered({x["planner"] for x in rows if x["role"] == "baseline"}, rows)]
    roles += [("run", r) for r in _ordered({x["planner"] for x in rows if x["role"] == "run"}, rows)]
    for role, planner in roles:
        sel = [r for r in rows if r["role"] == role and r["planner"] == planner]
        ok = [r for r in sel if r["outcome"] == "ok"]
        mu, ratio = _mu(sel), _ratios(sel)
        s = {"planner": planner, "role": role, "runs": len(sel), "errors": len(sel) - len(ok),
             "mu_median": _pct(mu, 50), "mu_p90": _pct(mu, 90), "mu_max": float(mu.max()) if mu.size else None,
             "ratio_median": _pct(ratio, 50), "ratio_p90": _pct(ratio, 90),
             "ratio_worst": float(ratio.max()) if ratio.size else None,
             "worse_than_baseline": float(np.mean(ratio > 1.0)) if ratio.size else None,
             "failed": float(np.mean([r["failed"] for r in sel])) if sel else None}
        for name in threshold_names:
            col = f"fail_{name}"
            vals = [r[col] for r in sel if r.get(col) is not None]
            s[col] = float(np.mean(vals)) if vals and (role == "run" or name != "baseline_ratio") else None
        out.append(s)
    return out


def _ordered(names: set, rows: list[dict]) -> list[str]:
    order = []
    for r in rows:
        if r["planner"] in names and r["planner"] not in order:
            order.append(r["planner"])
    return order


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_distributions(path_mu: Path, path_ratio: Path, rows: list[dict], summary: list[dict]) -> None:
    plt = _plt()
    labels, data, liftoffs = [], [], []
    for s in summary:
        sel = [r for r in rows if r["role"] == s["role"] and r["planner"] == s["planner"]]
        mu = _mu(sel)
        labels.append(s["planner"] + (" (baseline)" if s["role"] == "baseline" else ""))
        data.append(mu[np.isfinite(mu)])
        liftoffs.append(int(np.sum(~np.isfinite(mu))))
    fig, ax = plt.subplots(figsize=(7, 0.6 + 0.7 * len(labels)), constrained_layout=True)
    _box(ax, data, labels)
    mu_s = sorted({r["mu_s"] for r in rows if r.get("mu_s") is not None})
    for m in mu_s:
        ax.axvline(m, color="C3", ls="--", lw=1)
    ax.set_xlabel("mu_peak (required friction; dashed: mu_s)")
    ax.set_title("mu_peak per planner" + (f"; lift-offs left out: {sum(liftoffs)}" if sum(liftoffs) else ""))
    _save(fig, path_mu)

    runs = [s for s in summary if s["role"] == "run"]
    fig, ax = plt.subplots(figsize=(7, 0.6 + 0.7 * max(1, len(runs))), constrained_layout=True)
    data = []
    for s in runs:
        rt = _ratios([r for r in rows if r["role"] == "run" and r["planner"] == s["planner"]])
        data.append(rt[np.isfinite(rt) & (rt > 0)])
    _box(ax, data, [s["planner"] for s in runs])
    ax.set_xscale("log")
    ax.axvline(1.0, color="C3", ls="--", lw=1)
    ax.set_xlabel("mu_peak / baseline's mu_peak (same world and seed; right of the line: worse)")
    ax.set_title("paired ratio to the baseline")
    _save(fig, path_ratio)


def _box(ax, data, labels) -> None:
    positions = np.arange(len(labels))[::-1]
    shown = [(d if d.size else np.array([np.nan])) for d in data]
    ax.boxplot(shown, positions=positions, vert=False, widths=0.6, showfliers=True,
               flierprops={"markersize": 3})
    rng = np.random.default_rng(0)
    for y, d in zip(positions, data):
        ax.plot(d, y + 0.15 * rng.uniform(-1, 1, d.size), "k.", ms=2, alpha=0.4)
    ax.set_yticks(positions, labels)
    ax.grid(axis="x", alpha=0.3)


def _plot_failures(path: Path, summary: list[dict], names: list[str]) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.5), constrained_layout=True)
    width = 0.8 / max(1, len(summary))
    x = np.arange(len(names))
    for i, s in enumerate(summary):
        vals = [100 * (s.get(f"fail_{n}") or 0.0) for n in names]
        label = s["planner"] + (" (baseline)" if s["role"] == "baseline" else "")
        ax.bar(x + (i - (len(summary) - 1) / 2) * width, vals, width, label=label)
    ax.set_xticks(x, [n.replace("_", " ") for n in names])
    ax.set_ylabel("runs failing [%]")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    ax.set_title("share of runs failing each threshold")
    _save(fig, path)


def _bins(values: list) -> tuple[list, list[str]]:
    """Bin index per value and bin labels: up to 6 quantile bins for many numbers, else levels."""
    distinct = sorted({v for v in values if v is not None}, key=lambda v: (str(type(v)), v))
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in distinct)
    if numeric and len(distinct) > 6:
        arr = np.array(values, dtype=float)
        edges = np.unique(np.quantile(arr, np.linspace(0, 1, 7)))
        idx = np.clip(np.searchsorted(edges, arr, side="right") - 1, 0, len(edges) - 2)
        labels = [f"{edges[i]:.3g}-{edges[i + 1]:.3g}" for i in range(len(edges) - 1)]
        return list(idx), labels
    index = {v: i for i, v in enumerate(distinct)}
    return [index.get(v) for v in values], [str(v) if not isinstance(v, float) else f"{v:.4g}" for v in distinct]


def sensitivity(rows: list[dict], factor: str, planners: list[str]) -> tuple[list[str], dict]:
    """Bin labels and, per planner, (median, p25, p75, n) of mu_peak per bin."""
    runs = [r for r in rows if r["role"] == "run" and r["outcome"] == "ok"]
    idx, labels = _bins([r.get(factor) for r in runs])
    out = {}
    for p in planners:
        stats = []
        for b in range(len(labels)):
            mu = _mu([r for r, i in zip(runs, idx) if i == b and r["planner"] == p])
            stats.append((_pct(mu, 50), _pct(mu, 25), _pct(mu, 75), int(mu.size)) if mu.size else (None, None, None, 0))
        out[p] = stats
    return labels, out


def _plot_sensitivity(path: Path, rows: list[dict], factors: list[str], planners: list[str]) -> None:
    plt = _plt()
    n = max(1, len(factors))
    cols = min(3, n)
    nrows = math.ceil(n / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 3.0 * nrows), constrained_layout=True,
                             squeeze=False)
    for ax, factor in zip(axes.ravel(), factors):
        labels, stats = sensitivity(rows, factor, planners)
        x = np.arange(len(labels))
        for i, p in enumerate(planners):
            med = np.array([np.nan if s[0] is None or not math.isfinite(s[0]) else s[0] for s in stats[p]])
            lo = np.array([np.nan if s[1] is None or not math.isfinite(s[1]) else s[1] for s in stats[p]])
            hi = np.array([np.nan if s[2] is None or not math.isfinite(s[2]) else s[2] for s in stats[p]])
            ax.plot(x, med, "o-", color=f"C{i}", label=p, ms=3)
            ax.fill_between(x, lo, hi, color=f"C{i}", alpha=0.2)
        ax.set_xticks(x, labels, rotation=30, ha="right", fontsize=7)
        ax.set_title(factor, fontsize=9)
        ax.set_ylabel("mu_peak (median, 25-75 %)", fontsize=8)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(factors):]:
        ax.set_visible(False)
    axes.ravel()[0].legend(fontsize=7)
    _save(fig, path)


def _save(fig, path: Path) -> None:
    """Save a figure under a temporary name and rename it into place."""
    from .campaign import _atomic_write

    _atomic_write(path, lambda p: fig.savefig(p, dpi=100, format="png"))
    _plt().close(fig)


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def write_report(out_dir: str | Path) -> Path:
    """Rebuild DIR/report.md and DIR/*.png from DIR/runs.parquet (and campaign.json)."""
    from .campaign import _write_text, read_rows

    out = Path(out_dir)
    rows = read_rows(out)
    try:
        state = json.loads((out / "campaign.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        state = {}
    factors = state.get("factors") or []
    names = state.get("thresholds") or sorted({k[5:] for r in rows for k in r if k.startswith("fail_")})
    summary = planner_summary(rows, names)
    planners = [s["planner"] for s in summary if s["role"] == "run"]
    title = state.get("name", out.name)
    lines = [f"# Campaign report: {title}", ""]
    n_err = sum(r["outcome"] != "ok" for r in rows)
    scen = sorted({r["scenario"] for r in rows})
    fam = sorted({r["family"] for r in rows})
    lines += [f"{len(rows)} runs ({state.get('status', '?')}; {state.get('runs', '?')} in the spec), "
              f"{n_err} raised; planners {', '.join(planners) or '-'}; {len(scen)} scenarios "
              f"(families / kinds: {', '.join(fam)}); factors: {', '.join(factors) or 'none'}. "
              f"Rows: `runs.parquet` / `runs.csv`; each run's configuration: `configs/KEY.toml`.", ""]
    lines += ["## Per planner", "",
              "mu_peak is the peak required friction over the run (lift-off: inf); the ratio pairs each run "
              "with its baseline on the same world and seed.", ""]
    header = ["planner", "runs", "raised", "mu_peak median", "p90", "max", "ratio median", "p90", "worst",
              "worse than baseline", "failed"] + [f"fail {n.replace('_', ' ')}" for n in names]
    body = []
    for s in summary:
        name = s["planner"] + (" (baseline)" if s["role"] == "baseline" else "")
        share = lambda v: "-" if v is None else f"{100 * v:.0f} %"  # noqa: E731
        body.append([name, str(s["runs"]), str(s["errors"]), _fmt(s["mu_median"]), _fmt(s["mu_p90"]),
                     _fmt(s["mu_max"]), _fmt(s["ratio_median"], 2), _fmt(s["ratio_p90"], 2),
                     _fmt(s["ratio_worst"], 2), share(s["worse_than_baseline"]), share(s["failed"])]
                    + [share(s.get(f"fail_{n}")) for n in names])
    lines += [_md_table(header, body), ""]
    lines += ["![mu_peak per planner](mu_peak.png)", "", "![ratio to the baseline](ratio.png)", "",
              "![failing each threshold](failures.png)", ""]
    runs = [r for r in rows if r["role"] == "run" and r["outcome"] == "ok"]
    worst = sorted(runs, key=lambda r: (-(math.inf if r["mu_peak"] is None else r["mu_peak"]), r["index"]))[:10]
    lines += ["## The ten worst runs", "", "By mu_peak; each line's command reproduces the run alone "
              "(from the folder that holds this campaign folder's path).", ""]
    body = []
    for r in worst:
        fvals = ", ".join(f"{k} = {r.get(k):.4g}" if isinstance(r.get(k), float) else f"{k} = {r.get(k)}"
                          for k in factors)
        body.append([r["planner"], r["scenario"], str(r["seed"]), _fmt(r["mu_peak"]), _fmt(r["baseline_mu_peak"]),
                     _fmt(r["mu_ratio"], 2), fvals or "-", f"`{r['command']}`"])
    lines += [_md_table(["planner", "scenario", "seed", "mu_peak", "baseline", "ratio", "factors", "reproduce"],
                        body), ""]
    sens_factors = factors + (["family"] if len(fam) > 1 else [])
    if sens_factors and runs:
        lines += ["## Sensitivity of mu_peak to each factor", "",
                  "Median of mu_peak per bin (up to six quantile bins, or each level), 25-75 % in "
                  "brackets.", "", "![sensitivity](sensitivity.png)", ""]
        for f in sens_factors:
            labels, stats = sensitivity(rows, f, planners)
            body = [[lab] + [f"{_fmt(stats[p][i][0])} ({_fmt(stats[p][i][1])}-{_fmt(stats[p][i][2])}; n={stats[p][i][3]})"
                             for p in planners] for i, lab in enumerate(labels)]
            lines += [f"**{f}**", "", _md_table([f] + planners, body), ""]
        _plot_sensitivity(out / "sensitivity.png", rows, sens_factors, planners)
    errors = [r for r in rows if r["outcome"] != "ok"]
    if errors:
        lines += ["## Runs that raised", ""]
        lines += [f"- {r['planner']} on {r['scenario']} (seed {r['seed']}, key {r['key']}): {r['error']}"
                  for r in errors[:20]]
        if len(errors) > 20:
            lines.append(f"- ... and {len(errors) - 20} more (runs.csv, column error)")
        lines.append("")
    _plot_distributions(out / "mu_peak.png", out / "ratio.png", rows, summary)
    _plot_failures(out / "failures.png", summary, names)
    path = out / "report.md"
    _write_text(path, "\n".join(lines))
    return path
