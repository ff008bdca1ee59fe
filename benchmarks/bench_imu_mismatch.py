"""The IMU mismatch cases of issue 9 in the HIL (3DOF-FMPA, horizontal and wave).

A script, not a test: ``.venv/bin/python benchmarks/bench_imu_mismatch.py [--seeds 100 101 102]
[--cases ...] [--json FILE]`` runs each case on each seed and prints the mean and worst mu_peak
per scenario. The cases (see CASES): the IMU as configured by default; an IMU clock at 197 Hz
(free-running); IMUs at 50 Hz and 1 kHz (the firmware configured for 200 Hz; ``_fixed_r``: its
estimator keeps the 200 Hz noise figure, ``[estimator] track_sample_rate = false``); the IMU
0.3 m off-centre with the lever arm configured in the firmware;
accelerometer biases (0.2, -0.1) and (0.3, -0.3) m/s^2 (longitudinal, vertical) and (-0.3, 0.3);
a random-walk bias 20x the datasheet's. "ideal" switches every IMU imperfection off (the planner
alone). Tune on seeds the tests do not use (the tests use 0..9; these default to 100..102).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.harness import HilParams, run_hil  # noqa: E402
from hil.imu_model import ImuModelParams  # noqa: E402
from hil.vehicle import load_scenario  # noqa: E402
from tools.config import Config  # noqa: E402

_FIELDS = {f.name for f in dataclasses.fields(ImuModelParams)}
_HIL_FIELDS = {f.name for f in dataclasses.fields(HilParams)}
NEW_API = "imu_variation" in _HIL_FIELDS


def _bias(y: float, z: float):
    return (0.0, y, z) if NEW_API else (y, z)


def _case(name: str, base: Config) -> Config:
    """The configuration of one case (works before and after the realistic-IMU change)."""
    hil, fw = base.hil, base.firmware
    imu = hil.imu
    if name == "default":
        pass
    elif name == "ideal":
        imu = dataclasses.replace(imu, accel_bias_random_walk_m_s2_rt_s=0.0,
                                  gyro_bias_random_walk_rad_s_rt_s=0.0)
        if NEW_API:
            from hil.harness import ImuVariationParams
            hil = dataclasses.replace(hil, imu_variation=ImuVariationParams.none())
        hil = dataclasses.replace(hil, imu_lever_arm_m=(0.0, 0.0))
        fw = dataclasses.replace(fw, r_imu_vehicle_m=(0.0, 0.0))
    elif name.startswith("rate_"):   # rate_197hz, rate_1000hz, rate_1000hz_fixed_r ...
        rate, unit, rest = name[5:].partition("hz")
        if not unit or rest not in ("", "_fixed_r"):
            raise SystemExit(f"unknown case {name!r}")
        imu = dataclasses.replace(imu, rate_hz=float(rate))
        if rest:   # the estimator keeps the configured 200 Hz noise figure
            base = dataclasses.replace(base, estimator=dataclasses.replace(
                base.estimator, track_sample_rate=False))
    elif name == "lever_0.3m":
        hil = dataclasses.replace(hil, imu_lever_arm_m=(0.3, 0.0))
        fw = dataclasses.replace(fw, r_imu_vehicle_m=(0.3, 0.0))
    elif name.startswith("bias_"):
        y, z = (float(v) for v in name[5:].split("_"))
        imu = dataclasses.replace(imu, accel_bias_m_s2=_bias(y, z))
    elif name == "random_walk_20x":
        imu = dataclasses.replace(imu, accel_bias_random_walk_m_s2_rt_s=1e-3,
                                  gyro_bias_random_walk_rad_s_rt_s=2e-4)
    else:
        raise SystemExit(f"unknown case {name!r}")
    hil = dataclasses.replace(hil, imu=imu)
    return dataclasses.replace(base, hil=hil, firmware=fw)


CASES = ("ideal", "default", "rate_197hz", "rate_50hz", "rate_1000hz", "rate_1000hz_fixed_r",
         "lever_0.3m", "bias_0.2_-0.1", "bias_0.3_-0.3", "bias_-0.3_0.3", "random_walk_20x")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102])
    parser.add_argument("--cases", nargs="+", default=list(CASES))
    parser.add_argument("--scenarios", nargs="+", default=["horizontal", "wave"])
    parser.add_argument("--planner", default="fmpa3")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures there")
    args = parser.parse_args(argv)
    base = Config()
    out = {}
    print(f"{'case':<18}" + "".join(f"{s + ' mean':>16}{s + ' worst':>16}" for s in args.scenarios),
          flush=True)
    for case in args.cases:
        cfg = _case(case, base)
        row = {}
        for sname in args.scenarios:
            scenario = load_scenario(sname, cfg.scenario)
            mus = []
            for seed in args.seeds:
                t0 = time.perf_counter()
                m = run_hil(scenario, args.planner, cfg, seed=seed).metrics
                mus.append(m["mu_peak"])
                print(f"  {case} {sname} seed {seed}: mu_peak {m['mu_peak']:.4f} "
                      f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
            row[sname] = {"mean": sum(mus) / len(mus), "worst": max(mus), "runs": mus}
        out[case] = row
        print(f"{case:<18}" + "".join(f"{row[s]['mean']:>16.4f}{row[s]['worst']:>16.4f}"
                                      for s in args.scenarios), flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps({"seeds": args.seeds, "planner": args.planner,
                                         "cases": out}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
