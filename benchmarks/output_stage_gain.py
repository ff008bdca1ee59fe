"""How much of the planner's reference the drives realise through the output stage (gate open).

A script, not a test: ``.venv/bin/python benchmarks/output_stage_gain.py [--config F] [--plot PNG]``
prints |realised / reference| and its phase at a few frequencies for the configured planar output
stage (``[firmware]`` lead_acceleration_shelf_hz, lead_acceleration_hz, output_lead_s, the
reference drive) and for the stage before the shelf (the 5 Hz acceleration low-pass), in front of
the reference drive and of drives unlike it (the robustness campaign's range). It uses the exact
response of the supervisor's model of the legs (``TrayRealisation.frequency_response``, tested
against its time steps in tests/test_output_stage.py). ``--plot`` draws the gains
(docs/figures/output-stage-gain.png). docs/OUTPUT_STAGE.md explains the figures.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from firmware_py.supervisor import TrayRealisation  # noqa: E402
from tools.config import load_config  # noqa: E402

DRIVES = ((None, "reference drive"), ((4.0, 0.5, 0.004), "4 Hz / 0.5"), ((3.5, 0.58, 0.004), "3.5 Hz / 0.58"),
          ((2.2, 0.9, 0.012), "2.2 Hz / 0.9 / 12 ms"))
TABLE_HZ = (0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0)
OLD = dict(lead_acceleration_hz=5.0, lead_acceleration_shelf_hz=())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", help="a configuration file (default: the built-in defaults)")
    ap.add_argument("--plot", help="write the gains to this PNG")
    args = ap.parse_args(argv)
    params = load_config(args.config).firmware
    stages = (("configured", params), ("5 Hz low-pass (before)", dataclasses.replace(params, **OLD)))
    f = np.array(TABLE_HZ)
    print("realised / reference, gate open (|H| / phase deg):")
    print(f"{'stage':24s} {'drive':22s} " + " ".join(f"{x:>11g} Hz" for x in TABLE_HZ) + "   peak 1.5-10 Hz")
    band = np.linspace(1.5, 10.0, 200)
    for name, p in stages:
        for drive, label in DRIVES:
            model = TrayRealisation.of_output_stage(p, drive)
            h = model.frequency_response(f, gate=1.0)
            peak = np.abs(model.frequency_response(band, gate=1.0)).max()
            cells = " ".join(f"{abs(v):5.2f}/{np.degrees(np.angle(v)):+5.0f}  " for v in h)
            print(f"{name:24s} {label:22s} {cells}   {peak:.2f}")
    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fine = np.linspace(0.05, 12.0, 400)
        fig, ax = plt.subplots(figsize=(8, 4.5))
        for (name, p), style in zip(stages, ("-", "--")):
            for (drive, label), colour in zip(DRIVES, ("C0", "C1", "C2", "C3")):
                ax.plot(fine, np.abs(TrayRealisation.of_output_stage(p, drive).frequency_response(fine, gate=1.0)), style, color=colour,
                        label=f"{name}, {label}")
        ax.axhline(1.0, color="k", lw=0.6)
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel("|realised tray / planner reference|")
        ax.set_title("Output stage, gate open: what the drives make of the reference")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
