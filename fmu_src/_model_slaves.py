"""Generic slaves for a single-mode model of your own (no model knowledge here).

A slave file subclasses one of these and names its model and spec, e.g.::

    from _model_slaves import ModelInverseSlave
    from _spring_model import INVERSE_SPEC, MODEL

    class SpringInverse(ModelInverseSlave):
        model, spec = MODEL, INVERSE_SPEC

``build_fmus.py`` ships this file with every FMU, as ``_slave_support.py``.
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np
from _slave_support import SpecSlave, bind_package

bind_package("invdyn")  # before the package imports: see _slave_support

from invdyn.fmu_spec import params_from_values  # noqa: E402
from invdyn.generic import ForwardStepper, read_trajectory, simulate_inverse_table  # noqa: E402
from invdyn.results import grid_index  # noqa: E402


class ModelInverseSlave(SpecSlave):
    """The model driven along the smoothed ``trajectory`` table by inversion, computed once
    at initialisation; each step reads the result off (``*_hold`` held over the step)."""

    model: ClassVar[object]

    def initialize(self, parameters):
        params = params_from_values(self.spec, parameters, self.model.params)
        table = read_trajectory(parameters["trajectory"], self.model)
        self.result = simulate_inverse_table(self.model, params, table, a=parameters["a"], dt=parameters["dt"])
        self.set_outputs(self._at(self.start_time))

    def step(self, t, h):
        self.set_outputs(self._at(t + h))

    def _at(self, t):
        time = self.result["time"]
        k = grid_index(time, t)
        return {name: float(arr[k]) if name.endswith("_hold") else float(np.interp(t, time, arr))
                for name, arr in self.result.items() if name != "time"}


class ModelForwardSlave(SpecSlave):
    """The model stepped forward with its inputs held, from the ``<state>_start`` parameters."""

    model: ClassVar[object]

    def initialize(self, parameters):
        self.stepper = ForwardStepper(self.model, params_from_values(self.spec, parameters, self.model.params))
        self.stepper.reset({n: parameters[f"{n}_start"] for n in self.model.state_names})
        self.set_outputs(self.stepper.outputs())

    def step(self, t, h):
        self.stepper.step(t, h, {v.name: getattr(self, v.name) for v in self.spec.inputs})
        self.set_outputs(self.stepper.outputs())
