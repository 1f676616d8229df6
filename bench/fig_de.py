"""Analogues of the paper's Figs. 10 and 11: the diesel gas flow (DE) on the DE_DEMO set-points.

Fig. 10: desired lambda and x_egr (solid) and the forward simulation driven by the inverse
inputs (dashed), with the naive forward-in-time integration of the zero dynamics for contrast
(it leaves the plot within a fraction of a second of the first set-point change).
Fig. 11: the required inputs u_egr and A_vgt from the stable inversion.
The forward run is the one of the forward FMU: ``DEForwardStepper`` with each input held over
a 10 ms step. Writes docs/figures/fig10_de.png and docs/figures/fig11_de.png and prints the
numbers of the closing note (eigenvalues, iterations, residual, errors, timings).

    python bench/fig_de.py [--setpoints DE_DEMO] [--a 1.0] [--step 0.01]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from invdyn import de  # noqa: E402
from invdyn.de_simulation import (DEForwardStepper, load_setpoints, naive_forward_zero_dynamics,  # noqa: E402
                                  simulate_de_inverse)

OUT = Path(__file__).resolve().parent.parent / "docs" / "figures"


def replay(inverse, step: float):
    """The forward FMU's run: inputs sampled at each communication point and held over the step."""
    stepper = DEForwardStepper(inverse.params)
    t = np.arange(inverse.t[0], inverse.t[-1] + 1e-9, step)
    u = {k: np.interp(t, inverse.t, v) for k, v in inverse.inputs.items()}
    stepper.reset(u["u_egr"][0], u["A_vgt"][0])
    rows = [stepper.outputs()]
    for k in range(len(t) - 1):
        stepper.step(t[k], t[k + 1] - t[k], u["u_egr"][k], u["A_vgt"][k])
        rows.append(stepper.outputs())
    return t, {k: np.array([r[k] for r in rows]) for k in rows[0]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--setpoints", default="DE_DEMO", help="built-in name or CSV path")
    parser.add_argument("--a", type=float, default=1.0, help="implicit-driver half-width [s]")
    parser.add_argument("--step", type=float, default=0.01, help="forward communication step [s]")
    args = parser.parse_args(argv)
    table, P = load_setpoints(args.setpoints), de.DEParams()
    inverse = simulate_de_inverse(table, P, a=args.a)
    runs = [time.perf_counter()]
    for _ in range(5):
        simulate_de_inverse(table, P, a=args.a)
        runs.append(time.perf_counter())
    t_inv = min(np.diff(runs))
    started = time.perf_counter()
    t, fwd = replay(inverse, args.step)
    t_fwd = time.perf_counter() - started
    t_naive, eta_naive, message = naive_forward_zero_dynamics(table, P, a=args.a, bound=0.5)

    x, u = de.nominal(P)
    y = de.output(x, P)
    ref = {k: np.interp(t, inverse.t, inverse.reference[k]) for k in ("lambda", "x_egr")}
    errors = {k: float(np.max(np.abs(fwd[k] - ref[k]))) for k in ref}
    ranges = table.ranges
    print(f"stationary point: p_i = {x['p_i']:.6g} Pa, p_e = {x['p_e']:.6g} Pa, omega_t = {x['omega_t']:.6g} rad/s, "
          f"A_egr = {x['A_egr']:.4g} m2; u_egr = {u['u_egr']:.4g} m2, A_vgt = {u['A_vgt']:.5g} m2; "
          f"lambda = {float(y['lambda']):.4f}, x_egr = {float(y['x_egr']):.4f}")
    print("forward eigenvalues [1/s]:", np.round(de.forward_eigenvalues(x, u, P).real, 2),
          " paper:", de.PAPER_EIGENVALUES["forward"])
    print("zero-dynamics eigenvalues [1/s]:", np.round(inverse.zero_dynamics_eigenvalues.real, 2),
          " paper:", de.PAPER_EIGENVALUES["zero_dynamics"])
    print(f"Picard iterations {inverse.iterations}, fixed-point residual {inverse.residual:.2g}, "
          f"defect {inverse.defect:.2g}; increments {', '.join(f'{v:.1g}' for v in inverse.increments[:6])} ...")
    print(f"inverse {table.name} ({len(inverse.t)} grid points): {t_inv * 1e3:.0f} ms; forward replay "
          f"({len(t) - 1} steps of {args.step:g} s): {t_fwd * 1e3:.0f} ms")
    for k in errors:
        print(f"max |{k} forward - desired| = {errors[k]:.3g} = {errors[k] / ranges[k]:.2%} of the set-point range")
    print(f"naive forward integration of the zero dynamics: {message}")
    for note in inverse.notes[1:]:
        print(note)

    OUT.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 1, figsize=(7.5, 5.5), sharex=True)
    for ax, key, label in ((axes[0], "lambda", r"$\lambda$ [-]"), (axes[1], "x_egr", r"$x_{egr}$ [-]")):
        ax.plot(inverse.t, inverse.reference[key], "k-", lw=1.6, label="desired (smoothed set-point)")
        ax.plot(t, fwd[key], "C1--", lw=1.4, label="forward simulation, inverse inputs")
        ax.plot(table.time, getattr(table, "lambda_" if key == "lambda" else key), "C7:", lw=1.0,
                label="set-point table")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    # the naive IVP: show what lambda it implies only up to where it leaves the bound
    axes[0].axvline(t_naive[-1], color="C3", lw=0.8, ls="-.",
                    label=f"naive forward zero dynamics diverge ({t_naive[-1]:.2f} s)")
    axes[0].legend(fontsize=7, loc="upper right")
    axes[1].set_xlabel("time [s]")
    fig.suptitle(f"DE: desired and forward-simulated outputs ({table.name}, a = {inverse.a:g} s)", fontsize=10)
    fig.tight_layout()
    fig.savefig(OUT / "fig10_de.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(2, 1, figsize=(7.5, 5.5), sharex=True)
    axes[0].plot(inverse.t, inverse.inputs["u_egr"] * 1e4, "k-")
    axes[0].set_ylabel(r"$u_{egr}$ [cm$^2$]")
    axes[1].plot(inverse.t, inverse.inputs["A_vgt"] * 1e4, "k-")
    axes[1].set_ylabel(r"$A_{vgt}$ [cm$^2$]")
    axes[1].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(f"DE: required inputs from the stable inversion ({inverse.iterations} Picard iterations)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(OUT / "fig11_de.png", dpi=120)
    plt.close(fig)
    print(f"wrote {OUT / 'fig10_de.png'} and {OUT / 'fig11_de.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
