"""Analogues of the paper's Figs. 7 and 8: the flexible power train (FP) on part of NEDC,
forward simulation with the PID driver against inverse simulation.

Fig. 7: vehicle speed; Fig. 8: effective throttle area. Writes
docs/figures/fig7_fp_speed.png and docs/figures/fig8_fp_throttle.png.

    python bench/fig_fp.py [--start 40] [--stop 200]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from invdyn.cycles import load_cycle  # noqa: E402
from invdyn.fp import FPParams  # noqa: E402
from invdyn.forward_pid import simulate_forward_pid  # noqa: E402
from invdyn.inverse import simulate_inverse  # noqa: E402

OUT = Path(__file__).resolve().parent.parent / "docs" / "figures"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--start", type=float, default=40.0, help="window start [s]")
    parser.add_argument("--stop", type=float, default=200.0, help="window end [s]")
    args = parser.parse_args(argv)
    cycle, P = load_cycle("NEDC"), FPParams()
    inverse = simulate_inverse(cycle, P)
    forward = simulate_forward_pid(cycle, P)
    OUT.mkdir(parents=True, exist_ok=True)
    # the inverse run has idle prepended so that the cycle is at rest for a at its start; the
    # forward one a 5 s lead-in: align both on the cycle's own clock
    t_inv = inverse.t - float(inverse.t[-1] - cycle.duration)
    t_fwd = forward.t - float(forward.t[-1] - cycle.duration)
    win_i = (t_inv >= args.start) & (t_inv <= args.stop)
    win_f = (t_fwd >= args.start) & (t_fwd <= args.stop)
    for name, key, scale, label in (("fig7_fp_speed.png", "v", 3.6, "vehicle speed [km/h]"),
                                    ("fig8_fp_throttle.png", "A_eff", 1e6, "effective throttle area [mm$^2$]")):
        fig, ax = plt.subplots(figsize=(8, 3.5))
        if key == "v":
            ax.plot(cycle.time, cycle.speed * 3.6, color="0.6", lw=1, label="NEDC")
        ax.plot(t_fwd[win_f], getattr(forward, key)[win_f] * scale, lw=1, label="forward, PID driver")
        ax.plot(t_inv[win_i], getattr(inverse, key)[win_i] * scale, lw=1.2, label="inverse")
        ax.set_xlim(args.start, args.stop)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(label)
        ax.set_title(f"FP on NEDC: {'speed' if key == 'v' else 'throttle'}, forward vs inverse")
        ax.legend(loc="upper right", fontsize=8)
        fig.tight_layout()
        fig.savefig(OUT / name, dpi=120)
        plt.close(fig)
        print(OUT / name)
    roughness = {label: float(np.mean(np.abs(np.diff(r.A_eff[w], 2))))
                 for label, r, w in (("forward", forward, win_f), ("inverse", inverse, win_i))}
    print("mean |second difference| of A_eff [m2]: " + ", ".join(f"{k} {v:.3g}" for k, v in roughness.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
