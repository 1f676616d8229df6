"""FMU ``StiffPowertrainForward``: the stiff power train stepped forward from its inputs, from
rest with the engine idling (``SPForwardStepper.reset``). Variables: :data:`invdyn.fmu_spec.FORWARD`.
"""
from _slave_support import bind_package

bind_package("invdyn")  # before the package imports, in every slave file: see _slave_support

from _powertrain_slaves import PowertrainForwardSlave  # noqa: E402
from invdyn.fmu_spec import FORWARD  # noqa: E402
from invdyn.forward import SPForwardStepper  # noqa: E402
from invdyn.sp import SPParams  # noqa: E402


class StiffPowertrainForward(PowertrainForwardSlave):
    spec, params_type, stepper_type = FORWARD, SPParams, SPForwardStepper
