"""FMU ``FlexiblePowertrainForward``: the flexible power train stepped forward from its inputs,
from rest in neutral with the engine idling and the driveshaft relaxed
(``FPForwardStepper.reset``). Variables: :data:`invdyn.fmu_spec.FP_FORWARD`.
"""
from _slave_support import bind_package

bind_package("invdyn")  # before the package imports, in every slave file: see _slave_support

from _powertrain_slaves import PowertrainForwardSlave  # noqa: E402
from invdyn.fmu_spec import FP_FORWARD  # noqa: E402
from invdyn.fp import FPParams  # noqa: E402
from invdyn.fp_forward import FPForwardStepper  # noqa: E402


class FlexiblePowertrainForward(PowertrainForwardSlave):
    spec, params_type, stepper_type = FP_FORWARD, FPParams, FPForwardStepper
