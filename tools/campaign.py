"""``aac campaign SPEC.toml --out DIR``: many lockstep HIL runs on all cores or on a Dask cluster.

Each run is :func:`tools.hil.run_hil_spec`, the run behind ``aac hil`` (simulated clock, the
seed's noise: deterministic), planar and 3-D alike: a 3-D scenario (a built-in 3-D one,
``turn:SEED``, ``sill-left:SEED``, ``sill-right:SEED``, a 6-DOF file) runs the 6-DOF firmware
against the 3-D HIL world, as ``aac hil`` does (docs/HIL3D.md; the row's ``motion`` says which).
Runs go in a worker process: a local process pool by default (``--workers``,
default all cores; ``--workers 0`` runs in this process), or the workers of a Dask distributed
cluster with ``--scheduler tcp://HOST:PORT``. What is written in DIR:

    runs.parquet, runs.csv  one row per run, in the spec's order (whatever finished first)
    configs/<key>.toml      each run's configuration, for ``aac hil --config`` (the row's command)
    spec.toml, campaign.json the spec as run and the campaign's state (spec hash, counts, engine)
    report.md, *.png        the report (tools/campaign_report.py; ``aac campaign report DIR``)

Every file is written to a temporary name and renamed into place, so an interrupted campaign
leaves complete files. The tables are rewritten as runs finish (at most every 2 s), so Ctrl-C
keeps what finished; ``--resume`` then runs only the keys not yet in runs.parquet (the spec must
be unchanged). A run that raises is a row with ``outcome = "error"`` and the error's text.
The rows do not depend on the engine or the number of workers, except the measured ``wall_s``
and ``speed_x_realtime``.
"""
from __future__ import annotations

import json
import math
import os
import shlex
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Iterator

import numpy as np

from .campaign_spec import CampaignSpec, RunTask, load_spec, toml_dumps
from .config import ConfigError

__all__ = ["run_task", "campaign_command", "run_campaign", "assemble_rows", "read_rows", "write_rows",
           "METRIC_KEYS", "TIMING_COLUMNS", "CampaignError"]

METRIC_KEYS = ("mu_peak", "mu_rms", "mu_peak_finite", "f_n_min", "n_min_min", "theta2_peak", "slid",
               "tipped", "lifted", "leg_min", "leg_max", "theta2_rate_peak", "stroke_peak",
               "off_plane_peak", "tracking_error_peak_m")
BASELINE_KEYS = ("mu_peak", "mu_rms", "n_min_min", "slid", "tipped", "lifted", "outcome")
METRIC3D_KEYS = ("tilt_peak_rad", "tilt_rate_peak_rad_s", "stroke_peak_m", "yaw_peak_rad", "limits_exceeded",
                 "spin_margin_min", "spun", "mu_tx_peak", "mu_ty_peak")
"""summary.json's 3-D metrics (docs/HIL3D.md): empty on a planar run's row."""
TIMING_COLUMNS = ("wall_s", "speed_x_realtime")
"""Columns measured on the wall clock: the only ones that differ between engines."""

WORKER_COLUMNS = ("index", "key", "role", "planner", "scenario", "family", "scenario_seed", "seed",
                  "point", "mu_s", "runner", "motion", "planner_run") + METRIC_KEYS + METRIC3D_KEYS + (
                      "bringup_complete", "firmware_state_final", "outcome", "error") + TIMING_COLUMNS


DASK_CONNECT_TIMEOUT = "15s"
"""How long ``--scheduler`` waits for the scheduler to answer."""


class CampaignError(RuntimeError):
    """The campaign could not run (e.g. the Dask scheduler is unreachable)."""


def _family_of(scenario: str) -> tuple[str, int | None]:
    from hil.families import parse_family_spec

    try:
        parsed = parse_family_spec(scenario)
    except ValueError:
        parsed = None
    if parsed is not None:
        return parsed
    if scenario.lower().endswith(".csv"):
        return "file", None
    return scenario, None


def run_task(task: RunTask) -> dict:
    """One run in a worker: the row of :data:`WORKER_COLUMNS` (never raises for a failed run)."""
    from .config import config_from_dict
    from .hil import run_hil_spec

    family, scenario_seed = _family_of(task.scenario)
    row = {c: None for c in WORKER_COLUMNS}
    row.update(index=task.index, key=task.key, role=task.role, planner=task.planner,
               scenario=task.scenario, family=family, scenario_seed=scenario_seed, seed=task.seed,
               point=task.point)
    started = time.perf_counter()
    try:
        config = config_from_dict(task.table)
        row["mu_s"] = config.object.mu_s
        row["runner"] = "hil"
        result = run_hil_spec(task.scenario, task.planner, config, seed=task.seed)
        is_3d = result.record.contact3d is not None
        row["motion"] = "3d" if is_3d else "planar"
        row["planner_run"] = result.planner_name
        for k in METRIC_KEYS + (METRIC3D_KEYS if is_3d else ()):
            v = result.metrics.get(k)
            row[k] = None if v is None else (bool(v) if isinstance(v, (bool, np.bool_)) else float(v))
        row["bringup_complete"] = bool(result.diagnostics.get("bringup_complete"))
        row["firmware_state_final"] = str(result.diagnostics.get("firmware_state_final"))
        row["speed_x_realtime"] = result.timing.get("speed_x_realtime")
        row["outcome"] = "ok"
    except Exception as exc:  # noqa: BLE001 - a failed run is data, not the end of the campaign
        row["outcome"] = "error"
        last = traceback.extract_tb(exc.__traceback__)[-1:] if exc.__traceback__ else []
        where = f" (at {Path(last[0].filename).name}:{last[0].lineno})" if last else ""
        row["error"] = f"{type(exc).__name__}: {exc}{where}"
    row["wall_s"] = time.perf_counter() - started
    return row


# ------------------------------------------------------------------------------- rows and files


def _ratio(a, b, floor: float) -> float | None:
    if a is None:
        return math.inf  # lift-off
    if b is None:
        return 0.0  # the baseline lifted off, the run did not
    d = max(b, floor)
    return a / d if d > 0 else None


def hil_command_line(task: RunTask, out_dir: Path) -> str:
    """The one ``aac hil`` command line that reproduces ``task`` alone (planar or 3-D)."""
    cfg = out_dir / "configs" / f"{task.key}.toml"
    return " ".join(shlex.quote(x) for x in (
        "aac", "hil", "--scenario", task.scenario, "--planner", task.planner, "--seed", str(task.seed),
        "--config", str(cfg), "--out", f"out/run-{task.key}"))


def assemble_rows(spec: CampaignSpec, results: dict[str, dict], out_dir: Path) -> list[dict]:
    """The table's rows, in the spec's order, for the tasks that finished: the worker's columns,
    the factors, the paired baseline's metrics, the ratio, the thresholds, the command line."""
    th = spec.thresholds
    rows = []
    for task in spec.tasks:
        raw = results.get(task.key)
        if raw is None:
            continue
        row = {c: raw.get(c) for c in WORKER_COLUMNS}
        row.update(index=task.index, point=task.point)  # a resumed key keeps this spec's place
        for k in spec.factor_keys:
            v = task.factors.get(k)
            row[k] = json.dumps(list(v)) if isinstance(v, (list, tuple)) else v
        base = results.get(task.baseline_key) if task.baseline_key and task.role == "run" else None
        for k in BASELINE_KEYS:
            row[f"baseline_{k}"] = None if base is None else base.get(k)
        ok = row["outcome"] == "ok"
        row["mu_ratio"] = (_ratio(row["mu_peak"], row["baseline_mu_peak"], th.ratio_floor)
                           if ok and base is not None and base.get("outcome") == "ok" else None)
        limit = th.mu_peak_max if th.mu_peak_max > 0 else row["mu_s"]
        fails = {"mu_peak": ok and (row["mu_peak"] is None or (limit is not None and row["mu_peak"] > limit))}
        for name in ("slid", "tipped", "lifted"):
            if getattr(th, name):
                fails[name] = ok and bool(row[name])
        if th.baseline_ratio_max > 0:
            r = row["mu_ratio"]
            fails["baseline_ratio"] = r is not None and r > th.baseline_ratio_max
        for name, v in fails.items():
            row[f"fail_{name}"] = bool(v)
        row["failed"] = (not ok) or any(fails.values())
        row["config_file"] = f"configs/{task.key}.toml"
        row["command"] = hil_command_line(task, out_dir)
        rows.append(row)
    return rows


def _column_type(values: list):
    import pyarrow as pa

    present = [v for v in values if v is not None]
    if not present:
        return pa.string()
    if all(isinstance(v, bool) for v in present):
        return pa.bool_()
    if all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pa.int64()
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return pa.float64()
    return pa.string()


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _csv_cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_rows(out_dir: Path, rows: list[dict]) -> None:
    """DIR/runs.parquet and DIR/runs.csv, each replaced atomically."""
    import csv

    import pyarrow as pa
    import pyarrow.parquet as pq

    names: list[str] = []
    for r in rows:
        for k in r:
            if k not in names:
                names.append(k)
    arrays = {}
    for n in names:
        col = [r.get(n) for r in rows]
        tp = _column_type(col)
        if tp == pa.string():
            col = [None if v is None else (v if isinstance(v, str) else json.dumps(v)) for v in col]
        elif tp == pa.float64():
            col = [None if v is None else float(v) for v in col]
        arrays[n] = pa.array(col, type=tp)
    table = pa.table(arrays) if names else pa.table({})
    _atomic_write(out_dir / "runs.parquet", lambda p: pq.write_table(table, p))

    def write_csv(p: Path) -> None:
        with open(p, "w", encoding="utf-8", newline="") as handle:
            w = csv.writer(handle, lineterminator="\n")
            w.writerow(names)
            for r in rows:
                w.writerow([_csv_cell(r.get(n)) for n in names])

    _atomic_write(out_dir / "runs.csv", write_csv)


def read_rows(out_dir: Path) -> list[dict]:
    """The rows of DIR/runs.parquet ([] when there is none)."""
    import pyarrow.parquet as pq

    path = Path(out_dir) / "runs.parquet"
    if not path.exists():
        return []
    return pq.read_table(path).to_pylist()


def _write_text(path: Path, text: str) -> None:
    def w(p: Path) -> None:
        p.write_text(text, encoding="utf-8")

    _atomic_write(path, w)


# ------------------------------------------------------------------------------- engines


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and ends the pool


class _Serial:
    name = "serial"

    def __init__(self) -> None:
        self.workers = 1

    def run(self, tasks: list[RunTask]) -> Iterator[dict]:
        for t in tasks:
            yield run_task(t)

    def close(self, cancel: bool) -> None:
        pass


class _LocalPool:
    name = "local"

    def __init__(self, workers: int) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")  # one core per worker: no BLAS threads on top
        self.workers = workers
        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=_ignore_sigint)

    def run(self, tasks: list[RunTask]) -> Iterator[dict]:
        from concurrent.futures import as_completed

        futures = {self.pool.submit(run_task, t): t for t in tasks}
        for fut in as_completed(futures):
            task = futures[fut]
            try:
                yield fut.result()
            except Exception as exc:  # noqa: BLE001 - the worker process died
                yield _lost_row(task, exc)

    def close(self, cancel: bool) -> None:
        processes = list((getattr(self.pool, "_processes", None) or {}).values())
        self.pool.shutdown(wait=not cancel, cancel_futures=cancel)
        if cancel:  # the workers ignore SIGINT: end the runs under way, their rows are not kept
            for proc in processes:
                proc.terminate()
            for proc in processes:
                proc.join(timeout=10)


class _Dask:
    name = "dask"

    def __init__(self, address: str) -> None:
        try:
            from distributed import Client

            self.client = Client(address, timeout=DASK_CONNECT_TIMEOUT)
        except (OSError, TimeoutError) as exc:
            raise CampaignError(f"cannot reach the Dask scheduler at {address}: {exc}") from exc
        self.workers = len(self.client.scheduler_info().get("workers", {}))
        self.futures = []

    def run(self, tasks: list[RunTask]) -> Iterator[dict]:
        from distributed import as_completed

        self.futures = self.client.map(run_task, tasks, key=[f"aac-run-{t.key}" for t in tasks], pure=False)
        by_key = {f.key: t for f, t in zip(self.futures, tasks)}
        for fut in as_completed(self.futures):
            try:
                yield fut.result()
            except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker
                yield _lost_row(by_key[fut.key], exc)

    def close(self, cancel: bool) -> None:
        if cancel and self.futures:
            self.client.cancel(self.futures)
        self.client.close()


def _lost_row(task: RunTask, exc: BaseException) -> dict:
    family, scenario_seed = _family_of(task.scenario)
    row = {c: None for c in WORKER_COLUMNS}
    row.update(index=task.index, key=task.key, role=task.role, planner=task.planner, scenario=task.scenario,
               family=family, scenario_seed=scenario_seed, seed=task.seed, point=task.point,
               outcome="error", error=f"worker lost: {type(exc).__name__}: {exc}")
    return row


# ------------------------------------------------------------------------------- the campaign


def _progress(total: int, initial: int, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, disable=quiet, unit="run", dynamic_ncols=True,
                file=sys.stderr, desc="campaign", smoothing=0.1)


def prepare_out_dir(spec: CampaignSpec, out_dir: Path, resume: bool) -> dict[str, dict]:
    """Check DIR (a fresh campaign needs an empty or new DIR; --resume the same spec) and return
    the finished runs' worker rows by key."""
    state_path = out_dir / "campaign.json"
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out {out_dir}: exists and is not a folder")
    if state_path.exists() or (out_dir / "runs.parquet").exists():
        if not resume:
            raise ConfigError(f"--out {out_dir}: already holds a campaign (use --resume to continue it, "
                              f"or another folder)")
        try:
            state = json.loads(state_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"--out {out_dir}: cannot read campaign.json to resume: {exc}") from exc
        if state.get("spec_sha256") != spec.text_hash:
            raise ConfigError(f"--out {out_dir}: the spec changed since this campaign started "
                              f"(resume needs the same spec; use another folder)")
        keys = {t.key for t in spec.tasks}
        return {r["key"]: r for r in read_rows(out_dir) if r.get("key") in keys}
    try:
        (out_dir / "configs").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out_dir}: cannot create the folder: {exc.strerror or exc}") from exc
    if not os.access(out_dir, os.W_OK):
        raise ConfigError(f"--out {out_dir}: not writable")
    return {}


def run_campaign(spec: CampaignSpec, out_dir: Path, workers: int | None = None, scheduler: str | None = None,
                 resume: bool = False, quiet: bool = False, report: bool = True) -> dict:
    """Run (the rest of) the campaign; returns the summary (campaign.json's content)."""
    out_dir = Path(out_dir)
    results = prepare_out_dir(spec, out_dir, resume)
    (out_dir / "configs").mkdir(parents=True, exist_ok=True)
    for task in spec.tasks:  # one config per run, the same text whenever it is written
        path = out_dir / "configs" / f"{task.key}.toml"
        if not path.exists():
            _write_text(path, f"# aac campaign {spec.campaign.name}: run {task.key} "
                              f"({task.planner} on {task.scenario}, seed {task.seed})\n" + toml_dumps(task.table))
    if spec.path is not None:
        _write_text(out_dir / "spec.toml", spec.path.read_text(encoding="utf-8"))
    todo = [t for t in spec.tasks if t.key not in results]
    skipped = len(spec.tasks) - len(todo)
    if workers is None:
        workers = os.cpu_count() or 1
    if scheduler:
        engine = _Dask(scheduler)
    elif workers == 0 or not todo:
        engine = _Serial()
    else:
        engine = _LocalPool(min(workers, len(todo)))
    state = {"name": spec.campaign.name, "spec_sha256": spec.text_hash,
             "spec": str(spec.path) if spec.path else None, "runs": len(spec.tasks),
             "engine": engine.name, "workers": engine.workers, "status": "running",
             "factors": spec.factor_keys, "thresholds": spec.thresholds.names()}
    _write_text(out_dir / "campaign.json", json.dumps(state, indent=2) + "\n")
    started = time.monotonic()
    bar = _progress(len(spec.tasks), skipped, quiet)
    n_errors = n_failed = 0
    last_write = time.monotonic()
    interrupted = False
    try:
        for row in engine.run(todo):
            results[row["key"]] = row
            n_errors += row["outcome"] != "ok"
            bar.update(1)
            bar.set_postfix_str(f"raised {n_errors}", refresh=False)
            if time.monotonic() - last_write > 2.0:
                write_rows(out_dir, assemble_rows(spec, results, out_dir))
                last_write = time.monotonic()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        engine.close(cancel=interrupted)
        bar.close()
    rows = assemble_rows(spec, results, out_dir)
    write_rows(out_dir, rows)
    elapsed = time.monotonic() - started
    n_failed = sum(1 for r in rows if r["failed"])
    n_errors = sum(1 for r in rows if r["outcome"] != "ok")
    ran = len(rows) - skipped
    state.update(status="interrupted" if interrupted else "complete", finished=len(rows),
                 ran_now=ran, skipped=skipped, errors=n_errors, failed=n_failed,
                 wall_s=round(elapsed, 3),
                 runs_per_minute=round(60.0 * ran / elapsed, 2) if elapsed > 0 and ran else None)
    _write_text(out_dir / "campaign.json", json.dumps(state, indent=2) + "\n")
    if report and not interrupted:
        from .campaign_report import write_report

        try:
            write_report(out_dir)
        except KeyboardInterrupt:  # every run is kept; only the report is missing
            state["report"] = "interrupted: rebuild it with aac campaign report DIR"
            state["status"] = "interrupted"
            _write_text(out_dir / "campaign.json", json.dumps(state, indent=2) + "\n")
    return state


def _summary_line(state: dict, out_dir: Path) -> str:
    rate = state.get("runs_per_minute")
    rate_txt = f", {rate:.1f} runs/min" if rate else ""
    head = (f"campaign {state['name']}: {state['finished']}/{state['runs']} runs finished "
            f"({state['ran_now']} now, {state['skipped']} resumed), {state['errors']} raised, "
            f"{state['failed']} failed a threshold; {state['wall_s']:.0f} s on {state['engine']} "
            f"({state['workers']} workers){rate_txt}")
    if state["status"] == "interrupted":
        return head + f"; interrupted: kept {out_dir}/runs.parquet, continue with --resume"
    return head + f"; wrote {out_dir}/runs.parquet, runs.csv, report.md"


def campaign_command(args) -> int:
    """``aac campaign SPEC --out DIR ...`` and ``aac campaign report DIR``."""
    from .campaign_report import write_report

    if args.target == "report":
        if args.dir is None or args.out is not None:
            raise ConfigError("usage: aac campaign report DIR")
        out = Path(args.dir)
        if not (out / "runs.parquet").exists():
            raise ConfigError(f"{out}: no runs.parquet (not a campaign folder)")
        path = write_report(out)
        print(f"wrote {path}", file=sys.stderr)
        return 0
    if args.dir is not None:
        raise ConfigError(f"unexpected argument {args.dir!r} (aac campaign SPEC.toml --out DIR)")
    if args.out is None:
        raise ConfigError("aac campaign SPEC.toml needs --out DIR")
    if args.workers is not None and args.workers < 0:
        raise ConfigError(f"--workers must be >= 0, got {args.workers}")
    if args.scheduler and not args.scheduler.startswith(("tcp://", "tls://", "inproc://", "ws://", "wss://")):
        raise ConfigError(f"--scheduler must be an address like tcp://HOST:PORT, got {args.scheduler!r}")
    spec = load_spec(args.target)
    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops like Ctrl-C
    try:
        state = run_campaign(spec, args.out, workers=args.workers, scheduler=args.scheduler,
                             resume=args.resume, quiet=args.quiet)
    except CampaignError as exc:
        print(f"aac campaign: error: {exc}", file=sys.stderr)
        return 3
    finally:
        signal.signal(signal.SIGTERM, previous)
    print(_summary_line(state, Path(args.out)), file=sys.stderr)
    return 130 if state["status"] == "interrupted" else 0


def add_campaign_arguments(p) -> None:
    p.add_argument("target", metavar="SPEC.toml | report",
                   help="the campaign spec (docs/CAMPAIGNS.md), or 'report' to rebuild DIR/report.md")
    p.add_argument("dir", nargs="?", default=None, metavar="DIR", help="with 'report': the campaign folder")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="campaign folder (created)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local worker processes (default: all cores; 0: in this process)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on a Dask distributed cluster, e.g. tcp://10.0.0.5:8786 (its workers need the project installed)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted campaign in DIR (same spec)")
    p.add_argument("--quiet", action="store_true", help="no progress bar (the final summary line stays)")

