"""FMU ``DieselGasFlowForward``: the diesel gas flow (DE) stepped forward from its inputs.

Starts in the stationary state with the outputs ``lambda_start`` and ``x_egr_start``
(``DEForwardStepper.reset_to_outputs``; independent of the inputs, which a host may connect
only after initialisation); each step advances the model by ``h`` with the inputs held.
Variables: :data:`invdyn.de_spec.DE_FORWARD`.
"""
from _slave_support import SpecSlave, bind_package

bind_package("invdyn")  # before the package imports: see _slave_support

from invdyn.de_simulation import DEForwardStepper  # noqa: E402
from invdyn.de_spec import DE_FORWARD, de_params_from_values  # noqa: E402


class DieselGasFlowForward(SpecSlave):
    spec = DE_FORWARD

    def initialize(self, parameters):
        self.stepper = DEForwardStepper(de_params_from_values(self.spec, parameters))
        self.stepper.reset_to_outputs(parameters["lambda_start"], parameters["x_egr_start"])
        self.set_outputs(self.stepper.outputs())

    def step(self, t, h):
        self.stepper.step(t, h, self.u_egr, self.A_vgt)
        self.set_outputs(self.stepper.outputs())
