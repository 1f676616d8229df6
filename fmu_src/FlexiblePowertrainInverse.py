"""FMU ``FlexiblePowertrainInverse``: the flexible power train driven through a cycle by inversion.

At initialisation the cycle is loaded (built-ins from the FMU's ``resources/cycles``) and the
whole inverse simulation runs once, the driveshaft zero dynamics included; each step only
reads the result off at ``t + h``. Variables: :data:`invdyn.fmu_spec.FP_INVERSE`.
"""
from _slave_support import SpecSlave, bind_package

bind_package("invdyn")  # before the package imports: see _slave_support

from invdyn.cycles import load_cycle  # noqa: E402
from invdyn.fmu_spec import FP_INVERSE, params_from_values  # noqa: E402
from invdyn.fp import FPParams  # noqa: E402
from invdyn.inverse import simulate_inverse  # noqa: E402
from invdyn.results import FP_INVERSE_OUTPUTS, sample  # noqa: E402


class FlexiblePowertrainInverse(SpecSlave):
    spec = FP_INVERSE

    def initialize(self, parameters):
        params = params_from_values(self.spec, parameters, FPParams)
        cycle = load_cycle(parameters["cycle"], builtin_dir=self.resource_path("cycles"))
        self.result = simulate_inverse(cycle, params, a=parameters["a"], dt=parameters["dt"])
        for note in self.result.notes:   # tracking band, saturations, prepended idle
            self.report(f"{cycle.name}: {note}")
        self.set_outputs(sample(self.result, self.start_time, FP_INVERSE_OUTPUTS))

    def step(self, t, h):
        self.set_outputs(sample(self.result, t + h, FP_INVERSE_OUTPUTS))
