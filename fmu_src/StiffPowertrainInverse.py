"""FMU ``StiffPowertrainInverse``: the stiff power train driven through a cycle by inversion.

On the compiled hybrid inverse every power train runs (``invdyn.inverse``; ``build_fmus.py``
ships its numba cache in the FMU). Behaviour common to the power trains:
``_powertrain_slaves.PowertrainInverseSlave``. Variables: :data:`invdyn.fmu_spec.INVERSE`.
"""
from _slave_support import bind_package

bind_package("invdyn")  # before the package imports, in every slave file: see _slave_support

from _powertrain_slaves import PowertrainInverseSlave  # noqa: E402
from invdyn.fmu_spec import INVERSE  # noqa: E402
from invdyn.inverse import simulate_inverse  # noqa: E402
from invdyn.results import INVERSE_OUTPUTS  # noqa: E402
from invdyn.sp import SPParams  # noqa: E402

#: the values of ``solver`` that setups written for earlier versions set: one algorithm now
SOLVERS = {"compiled": simulate_inverse, "walker": simulate_inverse}


class StiffPowertrainInverse(PowertrainInverseSlave):
    spec, params_type, outputs = INVERSE, SPParams, INVERSE_OUTPUTS

    def solve(self, cycle, params, parameters):
        solver = SOLVERS.get(parameters["solver"])
        if solver is None:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {parameters['solver']!r}")
        return solver(cycle, params, a=parameters["a"], dt=parameters["dt"])
