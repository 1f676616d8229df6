"""FMU ``FlexiblePowertrainInverse``: the flexible power train driven through a cycle by inversion,
the driveshaft zero dynamics included. Behaviour common to the power trains:
``_powertrain_slaves.PowertrainInverseSlave``. Variables: :data:`invdyn.fmu_spec.FP_INVERSE`.
"""
from _slave_support import bind_package

bind_package("invdyn")  # before the package imports, in every slave file: see _slave_support

from _powertrain_slaves import PowertrainInverseSlave  # noqa: E402
from invdyn.fmu_spec import FP_INVERSE  # noqa: E402
from invdyn.fp import FPParams  # noqa: E402
from invdyn.inverse import simulate_inverse  # noqa: E402
from invdyn.results import FP_INVERSE_OUTPUTS  # noqa: E402


class FlexiblePowertrainInverse(PowertrainInverseSlave):
    spec, params_type, outputs = FP_INVERSE, FPParams, FP_INVERSE_OUTPUTS

    def solve(self, cycle, params, parameters):
        return simulate_inverse(cycle, params, a=parameters["a"], dt=parameters["dt"])
