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


def _mu_for_plot(mu: np.ndarray, cap: float = 1.0) -> np.ndarray:
    return np.minimum(np.where(np.isfinite(mu), mu, cap), cap)


def plot_run(path: Path, cols: dict[str, np.ndarray], title: str, mu_s: float,
             reference: dict[str, np.ndarray] | None = None, reference_label: str = "ideal simulation") -> None:
    """mu(t) with the vehicle's input, theta2(t), and the translation, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = cols["t"]
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True, constrained_layout=True)
    ax = axes[0]
    ax.plot(t, cols["ay1"], label="y1'' [m/s^2]")
    ax.plot(t, cols["az1"], label="z1'' [m/s^2]")
    ax.set_ylabel("vehicle acc.")
    ax2 = ax.twinx()
    ax2.plot(t, np.degrees(cols["theta1"]), "C2--", label="theta1 [deg]")
    ax2.set_ylabel("theta1 [deg]")
    ax.legend(loc="upper left"); ax2.legend(loc="upper right")
    ax.set_title(title)
    ax = axes[1]
    ax.plot(t, _mu_for_plot(cols["mu"]), label="mu required")
    if reference is not None:
        ax.plot(reference["t"], _mu_for_plot(reference["mu"]), "k:", label=f"mu, {reference_label}")
    ax.axhline(mu_s, color="r", lw=0.8, ls="--", label=f"mu_s = {mu_s}")
    ax.set_ylabel("required friction mu")
    ax.set_ylim(bottom=0)
    ax.legend(loc="upper right")
    ax = axes[2]
    ax.plot(t, np.degrees(cols["theta2"]), label="theta2 [deg]")
    ax.set_ylabel("tilt [deg]")
    ax3 = ax.twinx()
    ax3.plot(t, cols["theta2_d"], "C1", lw=0.8, label="theta2' [rad/s]")
    ax3.set_ylabel("rate [rad/s]")
    ax.legend(loc="upper left"); ax3.legend(loc="upper right")
    ax = axes[3]
    ax.plot(t, 100 * cols["y2"], label="y2 [cm]")
    ax.plot(t, 100 * cols["z2"], label="z2 [cm]")
    ax.set_ylabel("translation [cm]")
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper right")
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
