"""Campaign throughput and HIL speed (issue 8, item 7).

A script, not a test: ``.venv/bin/python benchmarks/bench_campaign.py [--spec S] [--skip-campaign]
[--profile]`` prints

- the HIL's real-time factor on a 20 s wave run at 200 Hz (fmpa3), wall and CPU, with the fast
  world (lockstep bus, exact drive steps) and with the old one (python-can virtual bus, RK4);
- runs per minute of a campaign (default campaigns/smoke.toml) on 1 and on 2 local workers, and
  the peak resident memory of the largest worker process;
- with ``--profile``, where the time of the 20 s run goes (cProfile, cumulative, top entries).

- with ``--profile``, where the time of the 20 s run goes: the CPU seconds of each part of the
  loop (firmware cycle, drive model, drive nodes' frame handling, IMU emulator, plant, bus; each
  part's own time, without the parts it calls) and the cProfile top entries (cumulative).

The machines here are shared (2 cores, several other jobs): figures vary by tens of percent with
the neighbours' load, so CPU time is printed beside wall time. Reported, never asserted. One
BLAS thread (as the campaign's workers run): "one core" is what the issue asks about.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy is imported

import argparse  # noqa: E402
import cProfile  # noqa: E402
import dataclasses  # noqa: E402
import io  # noqa: E402
import pstats  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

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


def cpu_split() -> tuple[float, float, list[tuple[str, float]]]:
    """(simulated s, CPU s, [(part, own CPU s)]) of the 20 s run: process_time around a few
    methods per step (their own time: a part's callees that are parts themselves are not
    counted twice); "rest" is the run's setup, loop bookkeeping and the record at the end."""
    from firmware_py.app import Firmware
    from hil import drive_model, drive_node, harness, imu_node, lockstep_bus, plant

    parts = [(Firmware, "cycle", "firmware cycle"),
             (drive_model.DriveModel, "advance", "drive model: integration"),
             (drive_model.DriveModel, "set_target", "drive model: SYNC targets"),
             (drive_node.DriveBank, "on_sync", "drive nodes: SYNC, TPDO packing"),
             (drive_node.DriveBank, "_on_rpdo", "drive nodes: RPDOs"),
             (imu_node.ImuNode, "advance", "IMU emulator (model, frames)"),
             (plant.Plant, "step", "plant: per step"),
             (plant.Plant, "record", "plant: record (FK of all rows, forces)"),
             (lockstep_bus.LockstepBus, "send", "lockstep bus: send (frame copies)"),
             (harness.HilWorld, "advance", "world: rest of advance"),
             (harness.HilWorld, "handle_firmware_frames", "world: rest of frame handling")]
    own: dict[str, float] = {}
    stack: list[float] = []
    originals = []

    def timed(fn, label):
        def wrapper(*args, **kwargs):
            t0 = time.process_time()
            stack.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                spent = time.process_time() - t0
                inner = stack.pop()
                own[label] = own.get(label, 0.0) + spent - inner
                if stack:
                    stack[-1] += spent
        return wrapper

    for cls, name, label in parts:
        originals.append((cls, name, getattr(cls, name)))
        setattr(cls, name, timed(getattr(cls, name), label))
    try:
        cfg = _wave_config("lockstep", "exact")
        cpu0 = time.process_time()
        r = run_hil(load_scenario("wave", cfg.scenario), "fmpa3", cfg, seed=0)
        cpu = time.process_time() - cpu0
    finally:
        for cls, name, fn in originals:
            setattr(cls, name, fn)
    rows = sorted(own.items(), key=lambda kv: -kv[1])
    rows.append(("rest (setup, loop, metrics)", cpu - sum(own.values())))
    return r.timing["hil_time_s"], cpu, rows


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

    # The first run in a process also pays its one-time costs (the drives' EDS files parsed, first
    # calls' caches); a campaign worker pays them once for all its runs, so the next run is what a
    # run of a campaign costs.
    for bus, integ in (("lockstep", "exact"), ("virtual", "rk4")):
        for which in ("first run in this process", "next run (as in a campaign worker)"):
            wall, cpu, mu = hil_speed(bus, integ)
            print(f"HIL 20 s wave, fmpa3, bus {bus:8s} drives {integ:5s}, {which}: {wall:5.2f}x real time "
                  f"(wall), {cpu:5.2f}x per CPU second; mu_peak {mu:.6f}")
    if args.profile:
        sim_s, cpu_s, rows = cpu_split()
        print(f"CPU split of the 20 s run (lockstep, exact; {cpu_s:.2f} s CPU for {sim_s:.1f} s "
              f"simulated = {sim_s / cpu_s:.2f}x, timers included):")
        for label, spent in rows:
            print(f"  {label:40s} {spent:6.3f} s {100.0 * spent / cpu_s:5.1f} %")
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
