"""The power trains' slaves, inverse and forward (SP and FP share them; their files name the model).

An inverse slave loads the cycle (built-ins from the FMU's ``resources/cycles``), runs the
whole inverse simulation once at initialisation and reads the result off at each step. It says
how long the cycle runs (output ``cycle_duration`` and an info message), warns when the host's
stop time ends the experiment before the cycle does, and warns once when a host steps past the
end (the outputs then hold their end values). A forward slave steps its model with the inputs
held. Both add the CO2 outputs to the fuel outputs.
"""
from __future__ import annotations

from abc import abstractmethod
from typing import ClassVar

from _slave_support import SpecSlave, bind_package

bind_package("invdyn")  # before the package imports (the slave file binds it too: see _slave_support)

from invdyn.cycles import load_cycle  # noqa: E402
from invdyn.fmu_spec import params_from_values  # noqa: E402
from invdyn.results import OutputTable, with_co2  # noqa: E402


class PowertrainInverseSlave(SpecSlave):
    """A power train driven through ``cycle`` by inversion, computed once at initialisation."""

    params_type: ClassVar[type]
    outputs: ClassVar[tuple]          # the results table the spec's outputs come from

    @abstractmethod
    def solve(self, cycle, params, parameters):
        """The inverse simulation (a :class:`invdyn.results.SimulationResult`)."""

    def initialize(self, parameters):
        params = params_from_values(self.spec, parameters, self.params_type)
        cycle = load_cycle(parameters["cycle"], builtin_dir=self.resource_path("cycles"))
        self.result = self.solve(cycle, params, parameters)
        self.table = OutputTable(self.result, self.outputs)     # read off at every step
        self.duration = float(self.result.t[-1])
        self.warned_past_end = False
        self.report(f"{cycle.name}: simulated from 0 to {self.duration:g} s (output cycle_duration)")
        for note in self.result.notes:   # tracking band, saturations, idle added at the ends
            self.report(f"{cycle.name}: {note}")
        if self.stop_time is not None and self.stop_time < self.duration - 1e-9:
            self.warn(f"the experiment stops at {self.stop_time:g} s, before the end of {cycle.name} at "
                      f"{self.duration:g} s (the default experiment is NEDC's): set the stop time to cycle_duration")
        self.set_outputs(self._at(self.start_time))

    def step(self, t, h):
        if t + h > self.duration + 1e-9 and not self.warned_past_end:
            self.warned_past_end = True
            self.warn(f"t = {t + h:g} s is past the end of the cycle at {self.duration:g} s: "
                      "the outputs hold their end values")
        self.set_outputs(self._at(t + h))

    def _at(self, t):
        return {**self.table.at(t), "cycle_duration": self.duration}


class PowertrainForwardSlave(SpecSlave):
    """A power train stepped forward from rest, idling, with the inputs held over each step."""

    params_type: ClassVar[type]
    stepper_type: ClassVar[type]

    def initialize(self, parameters):
        self.stepper = self.stepper_type(params_from_values(self.spec, parameters, self.params_type))
        self.stepper.reset()
        self.set_outputs(with_co2(self.stepper.outputs()))

    def step(self, t, h):
        self.stepper.step(t, h, self.A_eff, self.brake_force, self.gear, self.road_grade)
        self.set_outputs(with_co2(self.stepper.outputs()))
