"""The DE FMUs: valid, with units, and the round trip of Figs. 10-11.

fmpy runs ``DieselGasFlowInverse`` over the built-in DE_DEMO set-points; its ``u_egr`` and
``A_vgt`` drive ``DieselGasFlowForward`` open loop (fmpy holds each input over a step), and
the forward lambda and x_egr must come back to the set-points.
"""
from __future__ import annotations

import time

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.validation import validate_fmu

from invdyn.de_simulation import load_setpoints
from invdyn.de_spec import DE_SPECS

STEP = 0.01  # [s] the FMUs' default communication step
# 1 % of the set-point range (the target). The forward FMU holds each input over the
# 10 ms step, which delays the smooth inputs by half a step: measured 0.4 % of the range for
# lambda and x_egr; the inverse itself is exact to 1e-5 of the range (tests/test_de.py).
RANGE_FRACTION = 0.01


@pytest.mark.parametrize("name", sorted(DE_SPECS))
def test_de_fmus_validate_and_carry_units(fmu_paths, name):
    path = str(fmu_paths[name])
    assert not validate_fmu(path)
    md = read_model_description(path)
    spec = DE_SPECS[name]
    assert [v.name for v in md.modelVariables] == [v.name for v in spec.variables]
    for v in md.modelVariables:
        assert v.description
        if v.type == "Real":
            assert v.unit == spec[v.name].unit
    assert float(md.defaultExperiment.stopTime) >= load_setpoints("DE_DEMO").duration


def _inverse(fmu_paths, **start):
    return simulate_fmu(str(fmu_paths["DieselGasFlowInverse"]), step_size=STEP, output_interval=STEP,
                        start_values=start, output=["u_egr", "A_vgt", "lambda_ref", "x_egr_ref",
                                                    "p_i", "p_e", "omega_t", "A_egr"])


def _forward(fmu_paths, inverse, u_egr=None):
    signal = np.array(list(zip(inverse["time"], inverse["u_egr"] if u_egr is None else u_egr, inverse["A_vgt"])),
                      dtype=[("time", float), ("u_egr", float), ("A_vgt", float)])
    return simulate_fmu(str(fmu_paths["DieselGasFlowForward"]), step_size=STEP, output_interval=STEP,
                        input=signal, output=["lambda", "x_egr", "p_i", "p_e", "omega_t", "A_egr"])


def test_round_trip_reproduces_the_set_points(fmu_paths):
    started = time.perf_counter()
    inverse = _inverse(fmu_paths)
    print(f"inverse FMU over DE_DEMO: {time.perf_counter() - started:.2f} s")
    forward = _forward(fmu_paths, inverse)
    assert np.array_equal(forward["time"], inverse["time"])
    ranges = load_setpoints("DE_DEMO").ranges
    for out, ref in (("lambda", "lambda_ref"), ("x_egr", "x_egr_ref")):
        error = np.abs(forward[out] - inverse[ref])
        worst = int(np.argmax(error))
        print(f"{out}: max error {error[worst]:.3g} = {error[worst] / ranges[out]:.2%} of the range")
        assert error[worst] < RANGE_FRACTION * ranges[out], (
            f"{out} off by {error[worst]:.3g} at t = {inverse['time'][worst]:.2f} s")
    # the states agree as well (same 1 % budget, relative to their own excursion)
    for name in ("p_i", "p_e", "omega_t"):
        span = np.ptp(inverse[name])
        assert np.max(np.abs(forward[name] - inverse[name])) < RANGE_FRACTION * span


def test_round_trip_fails_without_the_egr_input(fmu_paths):
    """The round trip can fail: holding the EGR valve at its start value misses x_egr."""
    inverse = _inverse(fmu_paths)
    forward = _forward(fmu_paths, inverse, u_egr=np.full(len(inverse), inverse["u_egr"][0]))
    ranges = load_setpoints("DE_DEMO").ranges
    assert np.max(np.abs(forward["x_egr"] - inverse["x_egr_ref"])) > 0.2 * ranges["x_egr"]


def test_inverse_fmu_reports_a_bad_table(fmu_paths, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("time,lambda\n0,1.7\n5,1.7\n")
    with pytest.raises(Exception):
        _inverse(fmu_paths, setpoints=str(bad))


def test_forward_fmu_starts_stationary_at_the_demo_start(fmu_paths):
    """Independent of the inputs at initialisation (a host may connect them only afterwards):
    with the inputs that hold DE_DEMO's first set-points, nothing moves."""
    from invdyn import de
    from invdyn.de_spec import START_OUTPUTS

    demo = load_setpoints("DE_DEMO")
    assert START_OUTPUTS == (demo.lambda_[0], demo.x_egr[0])
    _, u = de.stationary_for_outputs(*START_OUTPUTS, de.DEParams())
    res = simulate_fmu(str(fmu_paths["DieselGasFlowForward"]), stop_time=1.0, step_size=STEP,
                       output_interval=STEP, start_values={"u_egr": 0.0, "A_vgt": 0.0}, output=["lambda"],
                       input=np.array([(0.0, u["u_egr"], u["A_vgt"])],
                                      dtype=[("time", float), ("u_egr", float), ("A_vgt", float)]))
    # the stationary solve converges to 1e-13; held inputs keep it there
    assert res["lambda"] == pytest.approx(START_OUTPUTS[0], rel=1e-9)
