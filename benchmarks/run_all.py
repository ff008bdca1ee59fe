"""Run every benchmark in turn (``make bench``); each prints its own table. On demand only."""
from __future__ import annotations

import runpy
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHMARKS = ("bench_simulate.py", "bench_planners.py", "bench_offline.py", "bench_hil.py", "bench_mpc.py",
              "bench_model3d.py", "bench_loop3d.py",
              "bench_latency3d.py")

if __name__ == "__main__":
    for name in BENCHMARKS:
        print(f"\n== {name} ==", flush=True)
        sys.argv = [str(HERE / name)]
        runpy.run_path(str(HERE / name), run_name="__main__")
