"""The read-off of a result at any time (invdyn.results.OutputTable, what the inverse FMUs do at
every communication point) against numpy's own interpolation, column by column."""
from __future__ import annotations

import numpy as np
import pytest

from invdyn import fp
from invdyn.cycles import KMH, Cycle
from invdyn.inverse import simulate_inverse
from invdyn.results import CO2_PER_KG_FUEL, FP_INVERSE_OUTPUTS, OutputTable, sample


@pytest.fixture(scope="module")
def result():
    cycle = Cycle("hill", np.array([0.0, 10.0, 25.0, 40.0, 55.0, 65.0]),
                  np.array([0.0, 0.0, 30.0, 30.0, 0.0, 0.0]) * KMH, source="test")
    return simulate_inverse(cycle, fp.FPParams())        # FP: its outputs include theta_d


def test_every_output_is_numpys_interpolation_or_the_step_value(result):
    """Off-grid times, grid points, both ends and outside the grid: linear outputs equal np.interp
    (which holds the end values outside), step means and the gear the value at the last grid
    point at or before t, CO2 3.17 times the fuel. Bound: round-off (the table interpolates as
    a + w (b - a), numpy as its own formula)."""
    table = OutputTable(result, FP_INVERSE_OUTPUTS)
    rng = np.random.default_rng(3)
    times = np.concatenate([rng.uniform(-5.0, result.t[-1] + 5.0, 300), result.t[::37], [0.0, result.t[-1]]])
    names = [n for n, _, _ in FP_INVERSE_OUTPUTS]
    for t in times:
        got = table.at(float(t))
        assert list(got) == names
        k = int(np.clip(np.searchsorted(result.t, t + 1e-9 * (result.t[1] - result.t[0]), side="right") - 1,
                        0, len(result.t) - 1))
        for name in names:
            if name in ("co2_rate", "co2_mass"):
                fuel = got["fuel_rate" if name == "co2_rate" else "fuel_mass"]
                assert got[name] == fuel * CO2_PER_KG_FUEL
            elif name == "gear":
                assert got[name] == int(result.gear[k]) and isinstance(got[name], int)
            elif name.endswith("_hold"):
                assert got[name] == getattr(result, name)[k]
            else:
                column = getattr(result, name)
                want = np.interp(t, result.t, column)
                assert got[name] == pytest.approx(want, rel=1e-12, abs=1e-12 * max(1.0, np.max(np.abs(column)))), \
                    (name, t)
    assert sample(result, 12.34, FP_INVERSE_OUTPUTS) == table.at(12.34)
