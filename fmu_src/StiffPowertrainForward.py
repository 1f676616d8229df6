"""FMU ``StiffPowertrainForward``: the stiff power train stepped forward from its inputs.

Starts at rest with the engine idling (``SPForwardStepper.reset``); each step advances the
model by ``h`` with the inputs held. Variables: :data:`invdyn.fmu_spec.FORWARD`.
"""
from _slave_support import SpecSlave, bind_package

bind_package("invdyn")  # before the package imports: see _slave_support

from invdyn.fmu_spec import FORWARD, params_from_values  # noqa: E402
from invdyn.forward import SPForwardStepper  # noqa: E402


class StiffPowertrainForward(SpecSlave):
    spec = FORWARD

    def initialize(self, parameters):
        self.stepper = SPForwardStepper(params_from_values(self.spec, parameters))
        self.stepper.reset()
        self.set_outputs(self.stepper.outputs())

    def step(self, t, h):
        self.stepper.step(t, h, self.A_eff, self.brake_force, self.gear)
        self.set_outputs(self.stepper.outputs())
