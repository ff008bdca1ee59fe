"""Run outputs: DIR/trajectory.csv, DIR/summary.json and plots, written all-or-nothing.

Everything is first written into a hidden staging folder inside DIR's parent and only then moved
into DIR, so an interrupted or failed run never leaves a half-written file behind.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

__all__ = ["write_csv", "write_json", "staged_output", "plot_run", "json_safe", "OutputPathError",
           "fmt_mu", "unactuated_reference", "run_figure",
           "check_output_dir", "check_output_file"]


def json_safe(value):
    """Plain JSON data: numpy scalars to Python, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    return value


def write_csv(path: Path, columns: dict[str, np.ndarray]) -> None:
    """One row per step; full float precision (repr), 'inf' where mu is infinite."""
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    with open(path, "w", encoding="utf-8", newline="\n") as handle:
        handle.write(",".join(names) + "\n")
        for row in data:
            handle.write(",".join(repr(float(v)) for v in row) + "\n")


def write_json(path: Path, data: dict) -> None:
    with open(path, "w", encoding="utf-8") as handle:
        json.dump(json_safe(data), handle, indent=2, sort_keys=False, allow_nan=False)
        handle.write("\n")


@contextmanager
def staged_output(out_dir: str | Path) -> Iterator[Path]:
    """Yield a staging folder; on success move its files into ``out_dir`` (replacing same-named
    files), on failure delete it and leave ``out_dir`` as it was."""
    out_dir = Path(out_dir)
    parent = out_dir.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.staging-", dir=parent))
    try:
        yield staging
        out_dir.mkdir(parents=True, exist_ok=True)
        for item in sorted(staging.iterdir()):
            os.replace(item, out_dir / item.name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def fmt_mu(value) -> str:
    """A friction coefficient for labels and messages: 3 significant digits (0.000415, 0.0349,
    0.408), 'inf' for lift-off, '-' when unknown."""
    if value is None:
        return "-"
    value = float(value)
    return "inf" if math.isinf(value) else f"{value:.3g}"


def unactuated_reference(t_s: np.ndarray, vehicle, model) -> dict[str, np.ndarray]:
    """The unactuated run's mu (flat tray at neutral) from the vehicle's motion alone
    (``vehicle``: the run's :class:`firmware_py.model.PlanarMotion`): the world form with the
    platform at rest; no planner, no simulation."""
    from firmware_py.model import PlanarMotion, contact_world

    t_s = np.asarray(t_s, dtype=float)
    contact = contact_world(vehicle, PlanarMotion.zeros((t_s.size,)), model)
    return {"t": t_s, "mu": np.asarray(contact.mu, dtype=float)}


def _peak(mu: np.ndarray) -> float:
    mu = np.asarray(mu, dtype=float)
    return float(np.max(mu)) if mu.size else math.nan


def _legend_outside(ax, *axes) -> None:
    """One legend for ``ax`` and its twins, right of the plot, so it never covers a curve."""
    handles, labels = [], []
    for a in (ax,) + axes:
        h, lab = a.get_legend_handles_labels()
        handles += h
        labels += lab
    ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.14 if axes else 1.01, 1.0),
              fontsize=8, borderaxespad=0.0)


def _mu_axis(ax, curves: list[tuple[np.ndarray, np.ndarray, str, dict]], mu_s: float) -> None:
    """mu on a log scale fitted to the curves (so 0.0004 and 0.4 are both legible), mu_s a
    dashed mark; mu = 0 and lift-off (inf) are drawn at the axis' ends."""
    peaks = [p for p in (_peak(np.where(np.isfinite(c[1]), c[1], 0.0)) for c in curves) if p > 0]
    top = 2.0 * max(peaks + [mu_s])
    bottom = 10.0 ** math.floor(math.log10(min(peaks) / 20.0)) if peaks else 1e-4
    for t, mu, label, style in curves:
        shown = np.clip(np.where(np.isfinite(mu), mu, top), bottom, top)
        ax.plot(t, shown, label=label, **style)
    ax.axhline(mu_s, color="r", lw=0.9, ls="--", label=f"mu_s = {mu_s:g} (slides above)")
    ax.set_yscale("log")
    ax.set_ylim(bottom, top)
    ax.set_ylabel("required friction mu [-]")
    ax.grid(True, which="major", axis="y", lw=0.4, alpha=0.5)


def plot_run(path: Path, cols: dict[str, np.ndarray], title: str, mu_s: float,
             reference: dict[str, np.ndarray] | None = None, reference_label: str = "ideal simulation",
             unactuated: dict[str, np.ndarray] | None = None) -> None:
    """One PNG of :func:`run_figure`."""
    import matplotlib.pyplot as plt

    fig = run_figure(cols, title, mu_s, reference, reference_label, unactuated)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_figure(cols: dict[str, np.ndarray], title: str, mu_s: float,
               reference: dict[str, np.ndarray] | None = None, reference_label: str = "ideal simulation",
               unactuated: dict[str, np.ndarray] | None = None):
    """The vehicle's input; mu(t) with the unactuated run (and ``reference``, e.g. the ideal
    simulation of a HIL run) as reference curves, peaks in the legend; the tilt and its rate;
    the translation. Legends sit outside the plots. Returns the matplotlib figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = cols["t"]
    fig, axes = plt.subplots(4, 1, figsize=(11, 10.5), sharex=True, constrained_layout=True)
    ax = axes[0]
    ax.plot(t, cols["ay1"], label="y1'' (forward)")
    ax.plot(t, cols["az1"], label="z1'' (up)")
    ax.set_ylabel("vehicle acc. [m/s^2]")
    ax2 = ax.twinx()
    ax2.plot(t, np.degrees(cols["theta1"]), "C2--", label="theta1 (pitch) [deg]")
    ax2.set_ylabel("vehicle pitch theta1 [deg]")
    _legend_outside(ax, ax2)
    ax.set_title(title)
    curves = [(t, cols["mu"], f"this run, peak {fmt_mu(_peak(cols['mu']))}", {"color": "C0", "lw": 1.3})]
    if reference is not None:
        curves.append((reference["t"], reference["mu"],
                       f"{reference_label}, peak {fmt_mu(_peak(reference['mu']))}",
                       {"color": "k", "ls": ":", "lw": 1.2}))
    if unactuated is not None:
        curves.append((unactuated["t"], unactuated["mu"],
                       f"unactuated (flat tray), peak {fmt_mu(_peak(unactuated['mu']))}",
                       {"color": "0.55", "lw": 1.0}))
    _mu_axis(axes[1], curves, mu_s)
    _legend_outside(axes[1])
    ax = axes[2]
    ax.plot(t, np.degrees(cols["theta2"]), label="theta2 (tilt) [deg]")
    ax.set_ylabel("tray tilt theta2 [deg]")
    ax3 = ax.twinx()
    ax3.plot(t, cols["theta2_d"], "C1", lw=0.8, label="theta2' (tilt rate) [rad/s]")
    ax3.set_ylabel("tilt rate [rad/s]")
    _legend_outside(ax, ax3)
    ax = axes[3]
    ax.plot(t, 100 * cols["y2"], label="y2 (forward)")
    ax.plot(t, 100 * cols["z2"], label="z2 (up)")
    ax.set_ylabel("tray translation [cm]")
    ax.set_xlabel("t [s]")
    _legend_outside(ax)
    return fig


class OutputPathError(ValueError):
    """An output path that cannot be written; the message names the option and the path."""


def _probe_writable(folder: Path, option: str, shown: Path) -> None:
    """Create and remove a file in ``folder``: the only test that also holds for root, read-only
    file systems and odd mounts (os.access says yes to root everywhere)."""
    try:
        handle, name = tempfile.mkstemp(prefix=".aac-probe-", dir=folder)
    except OSError as exc:
        raise OutputPathError(f"{option} {shown}: cannot write in {folder}: "
                              f"{exc.strerror or exc}") from exc
    os.close(handle)
    os.unlink(name)


def _existing_ancestor(path: Path, option: str, shown: Path) -> Path:
    base = path.parent
    while not base.exists():
        if base == base.parent:  # pragma: no cover - the root always exists
            break
        base = base.parent
    if not base.is_dir():
        raise OutputPathError(f"{option} {shown}: {base} is not a folder")
    return base


def check_output_dir(out_dir: str | Path, option: str = "--out") -> None:
    """Before a run: raise :class:`OutputPathError` when ``out_dir`` is an existing file or
    when neither it nor the folder the staging goes to (its parent, or the nearest existing
    ancestor) can be written. Creates nothing that stays."""
    shown = Path(out_dir)
    path = shown.resolve()
    if path.exists():
        if not path.is_dir():
            raise OutputPathError(f"{option} {shown}: exists and is not a folder")
        _probe_writable(path, option, shown)
        _probe_writable(path.parent, option, shown)
    else:
        _probe_writable(_existing_ancestor(path, option, shown), option, shown)


def check_output_file(path: str | Path, option: str = "--out") -> None:
    """Before writing one file: raise :class:`OutputPathError` when ``path`` is a folder or its
    folder (or the nearest existing ancestor) cannot be written."""
    shown = Path(path)
    path = shown.resolve()
    if path.is_dir():
        raise OutputPathError(f"{option} {shown}: is a folder, not a file")
    folder = path.parent if path.parent.exists() else _existing_ancestor(path, option, shown)
    if not folder.is_dir():
        raise OutputPathError(f"{option} {shown}: {folder} is not a folder")
    _probe_writable(folder, option, shown)
