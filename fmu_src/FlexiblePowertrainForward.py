"""FMU ``FlexiblePowertrainForward``: the flexible power train stepped forward from its inputs.

Starts at rest in neutral with the engine idling and the driveshaft relaxed
(``FPForwardStepper.reset``); each step advances the model by ``h`` with the inputs held.
Variables: :data:`invdyn.fmu_spec.FP_FORWARD`.
"""
from _slave_support import SpecSlave, bind_package

bind_package("invdyn")  # before the package imports: see _slave_support

from invdyn.fmu_spec import FP_FORWARD, params_from_values  # noqa: E402
from invdyn.fp import FPParams  # noqa: E402
from invdyn.fp_forward import FPForwardStepper  # noqa: E402


class FlexiblePowertrainForward(SpecSlave):
    spec = FP_FORWARD

    def initialize(self, parameters):
        self.stepper = FPForwardStepper(params_from_values(self.spec, parameters, FPParams))
        self.stepper.reset()
        self.set_outputs(self.stepper.outputs())

    def step(self, t, h):
        self.stepper.step(t, h, self.A_eff, self.brake_force, self.gear)
        self.set_outputs(self.stepper.outputs())
