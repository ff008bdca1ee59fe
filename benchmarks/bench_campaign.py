"""Campaign throughput and HIL speed (issue 8, item 7).

A script, not a test: ``.venv/bin/python benchmarks/bench_campaign.py [--spec S] [--skip-campaign]
[--profile]`` prints

- the HIL's real-time factor on a 20 s wave run at 200 Hz (fmpa3), wall and CPU, with the fast
  world (lockstep bus, exact drive steps) and with the old one (python-can virtual bus, RK4);
- runs per minute of a campaign (default campaigns/smoke.toml) on 1 and on 2 local workers, and
  the peak resident memory of the largest worker process;
- with ``--profile``, where the time of the 20 s run goes (cProfile, cumulative, top entries).

The machines here are shared (2 cores, several other jobs): figures vary by tens of percent with
the neighbours' load, so CPU time is printed beside wall time. Reported, never asserted.
"""
from __future__ import annotations

import argparse
import cProfile
import dataclasses
import io
import pstats
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.harness import run_hil  # noqa: E402
from hil.vehicle import WaveParams, load_scenario  # noqa: E402
from tools.campaign import run_campaign  # noqa: E402
from tools.campaign_spec import load_spec  # noqa: E402
from tools.config import Config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _wave_config(bus: str, integrator: str) -> Config:
    base = Config()
    return dataclasses.replace(
        base,
        scenario=dataclasses.replace(base.scenario, wave=dataclasses.replace(WaveParams(), duration_s=20.0)),
        hil=dataclasses.replace(base.hil, bus_interface=bus,
                                drive=dataclasses.replace(base.hil.drive, integrator=integrator)))


def hil_speed(bus: str, integrator: str) -> tuple[float, float, float]:
    """(wall x real time, CPU x real time, mu_peak) of the 20 s wave run."""
    cfg = _wave_config(bus, integrator)
    cpu0 = time.process_time()
    r = run_hil(load_scenario("wave", cfg.scenario), "fmpa3", cfg, seed=0)
    cpu = time.process_time() - cpu0
    return r.timing["speed_x_realtime"], r.timing["hil_time_s"] / cpu, r.metrics["mu_peak"]


def profile_run(top: int) -> str:
    cfg = _wave_config("lockstep", "exact")
    prof = cProfile.Profile()
    prof.enable()
    run_hil(load_scenario("wave", cfg.scenario), "fmpa3", cfg, seed=0)
    prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("cumulative").print_stats(top)
    return out.getvalue()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spec", type=Path, default=ROOT / "campaigns" / "smoke.toml")
    parser.add_argument("--skip-campaign", action="store_true", help="only the HIL speed")
    parser.add_argument("--profile", action="store_true", help="cProfile of the 20 s run")
    args = parser.parse_args(argv)

    for bus, integ in (("lockstep", "exact"), ("virtual", "rk4")):
        wall, cpu, mu = hil_speed(bus, integ)
        print(f"HIL 20 s wave, fmpa3, bus {bus:8s} drives {integ:5s}: {wall:5.2f}x real time (wall), "
              f"{cpu:5.2f}x per CPU second; mu_peak {mu:.6f}")
    if args.profile:
        print(profile_run(35))
    if args.skip_campaign:
        return 0
    spec = load_spec(args.spec)
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            started = time.monotonic()
            state = run_campaign(spec, Path(tmp) / "c", workers=workers, quiet=True, report=False)
            wall = time.monotonic() - started
        print(f"campaign {spec.campaign.name}: {state['finished']} runs on {workers} worker(s) in {wall:.1f} s "
              f"= {60.0 * state['finished'] / wall:.1f} runs/min ({state['errors']} raised)")
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    print(f"peak resident memory of the largest worker process: {peak_mb:.0f} MB")
    print("(shared 2-core machine: wall-clock figures vary with the other jobs' load)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
