"""A model of your own (examples/spring): defined once, inverted by the engine, built into an
inverse and a forward FMU by build_fmus.py, and round-tripped through fmpy."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from fmpy import simulate_fmu
from fmpy.validation import validate_fmu

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "spring"
STEP = 0.01   # [s] communication step = the inverse's grid


def test_own_model_fmus_round_trip(build_fmus, tmp_path):
    built = build_fmus.build_all(tmp_path / "fmus", src_dir=EXAMPLE)
    assert sorted(built) == ["SpringForward", "SpringInverse"]
    for fmu in built.values():
        assert not validate_fmu(str(fmu))
    inverse = simulate_fmu(str(built["SpringInverse"]), stop_time=10.0, step_size=STEP, output_interval=STEP,
                           start_values={"trajectory": str(EXAMPLE / "trajectory.csv")},
                           output=["x_ref", "x", "xd", "F", "F_hold"])
    # the engine's inverse of m x'' + c x' + k x = F holds the mass still at the end: F = k x
    assert abs(inverse["F"][-1] - 50.0 * inverse["x"][-1]) < 1e-9
    assert inverse["F"].max() > 4.0          # it did push the mass (5 N holds it at 0.1 m)
    signal = np.zeros(len(inverse), dtype=[("time", float), ("F", float)])
    signal["time"], signal["F"] = inverse["time"], inverse["F_hold"]
    forward = simulate_fmu(str(built["SpringForward"]), stop_time=inverse["time"][-1], step_size=STEP,
                           output_interval=STEP, input=signal, output=["x"],
                           start_values={"x_start": inverse["x"][0], "xd_start": inverse["xd"][0]})
    # holding the step means of a smooth force: the position error is O(dt^3) per step, far
    # below 1e-5 m on a 0.1 m move (measured in process: 3.5e-7 m)
    assert np.max(np.abs(forward["x"] - inverse["x_ref"])) < 1e-5
    # negative control: the same force 0.1 s late moves the mass measurably off the reference
    signal["F"] = np.roll(inverse["F"], 10)
    late = simulate_fmu(str(built["SpringForward"]), stop_time=inverse["time"][-1], step_size=STEP,
                        output_interval=STEP, input=signal, output=["x"],
                        start_values={"x_start": inverse["x"][0], "xd_start": inverse["xd"][0]})
    assert np.max(np.abs(late["x"] - inverse["x_ref"])) > 1e-3
