"""FMU ``StiffPowertrainInverse``: the stiff power train driven through a cycle by inversion.

At initialisation the cycle is loaded (built-ins from the FMU's ``resources/cycles``) and the
whole inverse simulation runs once (by default on the compiled kernel, ``invdyn.batch``, whose
numba cache ``build_fmus.py`` ships in the FMU); each step only reads the result off at ``t + h``.
Variables: :data:`invdyn.fmu_spec.INVERSE`.
"""
from _slave_support import SpecSlave, bind_package

bind_package("invdyn")  # before the package imports: see _slave_support

from invdyn.batch import simulate_inverse_compiled  # noqa: E402
from invdyn.cycles import load_cycle  # noqa: E402
from invdyn.fmu_spec import INVERSE, params_from_values  # noqa: E402
from invdyn.results import sample  # noqa: E402


def _walker(*args, **kwargs):
    from invdyn.inverse import simulate_inverse  # imports scipy.integrate (0.4 s): only when asked for
    return simulate_inverse(*args, **kwargs)


SOLVERS = {"compiled": simulate_inverse_compiled, "walker": _walker}


class StiffPowertrainInverse(SpecSlave):
    spec = INVERSE

    def initialize(self, parameters):
        solver = SOLVERS.get(parameters["solver"])
        if solver is None:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {parameters['solver']!r}")
        params = params_from_values(self.spec, parameters)
        cycle = load_cycle(parameters["cycle"], builtin_dir=self.resource_path("cycles"))
        self.result = solver(cycle, params, a=parameters["a"], dt=parameters["dt"])
        for note in self.result.notes:   # tracking band, saturations, prepended idle
            self.report(f"{cycle.name}: {note}")
        self.set_outputs(sample(self.result, self.start_time))

    def step(self, t, h):
        self.set_outputs(sample(self.result, t + h))
