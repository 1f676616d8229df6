"""FMU ``DieselGasFlowInverse``: the diesel gas flow (DE) inverted over a set-point table.

At initialisation the set-point table is loaded (built-ins from the FMU's copy of the package)
and the whole stable inversion runs once; each step only reads the result off at ``t + h``.
Variables: :data:`invdyn.de_spec.DE_INVERSE`.
"""
from _slave_support import SpecSlave, bind_package

bind_package("invdyn")  # before the package imports: see _slave_support

from invdyn.de_simulation import load_setpoints, simulate_de_inverse  # noqa: E402
from invdyn.de_spec import DE_INVERSE, de_params_from_values  # noqa: E402


class DieselGasFlowInverse(SpecSlave):
    spec = DE_INVERSE

    def initialize(self, parameters):
        params = de_params_from_values(self.spec, parameters)
        table = load_setpoints(parameters["setpoints"], builtin_dir=self.resource_path("invdyn", "setpoints"))
        self.result = simulate_de_inverse(table, params, a=parameters["a"], dt=parameters["dt"])
        for note in self.result.notes:   # iterations, residual, eigenvalues, infeasible stretches
            self.report(f"{table.name}: {note}")
        self.set_outputs(self.result.outputs_at(self.start_time))

    def step(self, t, h):
        self.set_outputs(self.result.outputs_at(t + h))
