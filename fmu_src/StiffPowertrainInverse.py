"""FMU ``StiffPowertrainInverse``: the stiff power train driven through a cycle by inversion.

By default on the compiled kernel (``invdyn.batch``, whose numba cache ``build_fmus.py`` ships
in the FMU); ``solver = walker`` runs the adaptive walker. Behaviour common to the power trains:
``_powertrain_slaves.PowertrainInverseSlave``. Variables: :data:`invdyn.fmu_spec.INVERSE`.
"""
from _slave_support import bind_package

bind_package("invdyn")  # before the package imports, in every slave file: see _slave_support

from _powertrain_slaves import PowertrainInverseSlave  # noqa: E402
from invdyn.batch import simulate_inverse_compiled  # noqa: E402
from invdyn.fmu_spec import INVERSE  # noqa: E402
from invdyn.results import INVERSE_OUTPUTS  # noqa: E402
from invdyn.sp import SPParams  # noqa: E402


def _walker(*args, **kwargs):
    from invdyn.inverse import simulate_inverse  # imports scipy.integrate (0.4 s): only when asked for
    return simulate_inverse(*args, **kwargs)


SOLVERS = {"compiled": simulate_inverse_compiled, "walker": _walker}


class StiffPowertrainInverse(PowertrainInverseSlave):
    spec, params_type, outputs = INVERSE, SPParams, INVERSE_OUTPUTS

    def solve(self, cycle, params, parameters):
        solver = SOLVERS.get(parameters["solver"])
        if solver is None:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {parameters['solver']!r}")
        return solver(cycle, params, a=parameters["a"], dt=parameters["dt"])
