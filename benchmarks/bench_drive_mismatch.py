"""Drives unlike the firmware's model: mu_peak in the HIL with and without ``aac identify``.

A script, not a test: ``.venv/bin/python benchmarks/bench_drive_mismatch.py [--workers N]
[--seeds 100,101] [--quick]`` runs the default planner (3DOF-FMPA) in the HIL on horizontal and
wave against emulated drives of other bandwidth / damping / transport delay than the firmware's
nominal model (3 Hz, 0.7, 4 ms), and prints two tables (worst over the seeds):

- without identification: the firmware keeps its nominal model, over the corners of
  2.2-4 Hz x 0.5-0.9 x 0-12 ms and a few interior points (issue 9: <= 0.06);
- with identification: for each case the drives are first identified in the HIL
  (``tools.identify.identify_in_hil``, the procedure of ``aac identify --hil``; with
  ``--identify-legs 1`` (default) leg 1 only, its fit applied to all six since the grid's
  drives are equal) and the firmware runs with the identified model, over the corners of
  2-5 Hz x 0.4-1.0 x 2-20 ms and interior points (issue 9: <= 0.05); the fitted values are
  printed beside the true ones.

Seeds 100.. are not the acceptance tests' (they use hil.seed = 0). Each HIL run takes a few
seconds; the full grid is a few hundred runs' worth of CPU: use --workers and --quick.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

NOMINAL = (3.0, 0.7, 0.004)
NO_ID_CORNERS = list(itertools.product((2.2, 4.0), (0.5, 0.9), (0.0, 0.012)))
NO_ID_INTERIOR = [(2.6, 0.7, 0.008), (3.5, 0.6, 0.002), (3.0, 0.8, 0.012), (3.5, 0.5, 0.006)]
ID_CORNERS = list(itertools.product((2.0, 5.0), (0.4, 1.0), (0.002, 0.020)))
ID_INTERIOR = [(3.0, 0.7, 0.004), (2.5, 0.55, 0.012), (4.0, 0.8, 0.008), (4.5, 0.5, 0.016)]


def _config(drive, firmware_keys=None):
    from tools.config import Config

    base = Config()
    bw, zeta, delay = drive
    hil = dataclasses.replace(base.hil, drive=dataclasses.replace(
        base.hil.drive, bandwidth_hz=bw, damping=zeta, transport_delay_s=delay))
    cfg = dataclasses.replace(base, hil=hil)
    if firmware_keys:
        cfg = dataclasses.replace(cfg, firmware=dataclasses.replace(cfg.firmware, **firmware_keys))
    return cfg


def _identify(drive, legs):
    from tools.identify import ExcitationParams, fits_to_firmware_keys, identify_in_hil

    runner = identify_in_hil(_config(drive), legs, ExcitationParams(), seed=100)
    if runner.phase != "done":
        raise RuntimeError(f"identification failed: {runner.error}")
    fits = runner.fit()
    if len(legs) == 1:  # equal drives: the one fit for every leg
        fits = {leg: fits[legs[0]] for leg in range(1, 7)}
    keys = fits_to_firmware_keys(fits)
    return {k: tuple(v) if isinstance(v, list) else v for k, v in keys.items()}


def _job(args):
    """(drive, identify legs or None, seeds) -> result row."""
    drive, legs, seeds = args
    from hil.harness import run_hil
    from hil.vehicle import load_scenario

    t0 = time.perf_counter()
    keys = _identify(drive, legs) if legs else None
    cfg = _config(drive, keys)
    mu = {}
    for scenario in ("horizontal", "wave"):
        mu[scenario] = max(run_hil(load_scenario(scenario, cfg.scenario), "fmpa3", cfg, seed=s)
                           .metrics["mu_peak"] for s in seeds)
    return {"drive": drive, "keys": keys, "mu": mu, "wall_s": time.perf_counter() - t0}


def _print_table(title, rows, bound):
    print(f"\n{title} (bound {bound}; worst over the seeds)")
    print(f"{'bandwidth [Hz]':>14} {'damping':>8} {'delay [ms]':>10} {'horizontal':>11} {'wave':>8}"
          f"{'   fitted bandwidth / damping / delay':s}")
    for r in rows:
        bw, zeta, delay = r["drive"]
        fitted = ""
        if r["keys"]:
            k = r["keys"]
            fitted = (f"   {k['drive_bandwidth_hz']:.3f} / {k['drive_damping']:.3f} / "
                      f"{1e3 * k['drive_delay_s']:.2f} ms")
        flag = lambda v: "*" if v > bound else " "  # noqa: E731
        print(f"{bw:>14.2f} {zeta:>8.2f} {1e3 * delay:>10.1f} {r['mu']['horizontal']:>10.4f}"
              f"{flag(r['mu']['horizontal'])} {r['mu']['wave']:>7.4f}{flag(r['mu']['wave'])}{fitted}")
    worst = max(max(r["mu"].values()) for r in rows)
    print(f"worst {worst:.4f} ({'within' if worst <= bound else 'ABOVE'} {bound})")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    parser.add_argument("--seeds", default="100", help="comma-separated HIL seeds (default 100)")
    parser.add_argument("--identify-legs", default="1", help="legs identified per case (default 1)")
    parser.add_argument("--quick", action="store_true", help="corners only")
    parser.add_argument("--only", choices=("without", "with"), default=None, help="one table only")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    legs = [int(v) for v in args.identify_legs.split(",")]
    jobs = []
    if args.only != "with":
        cases = [NOMINAL] + NO_ID_CORNERS + ([] if args.quick else NO_ID_INTERIOR)
        jobs += [("without", (c, None, seeds)) for c in cases]
    if args.only != "without":
        cases = ID_CORNERS + ([] if args.quick else ID_INTERIOR)
        jobs += [("with", (c, legs, seeds)) for c in cases]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        results = list(pool.map(_job, [j[1] for j in jobs]))
    rows = {"without": [], "with": []}
    for (kind, _), r in zip(jobs, results):
        rows[kind].append(r)
    if rows["without"]:
        _print_table("Without identification (firmware model 3 Hz, 0.7, 4 ms)", rows["without"], 0.06)
    if rows["with"]:
        _print_table("With identification (aac identify in the HIL, then the run)", rows["with"], 0.05)
    print(f"\n{len(jobs)} cases, seeds {seeds}, {time.perf_counter() - t0:.0f} s wall")
    return 0


if __name__ == "__main__":
    sys.exit(main())
