"""FMU ``SpringForward``: the mass-spring-damper stepped forward from its force."""
from _model_slaves import ModelForwardSlave
from _spring_model import FORWARD_SPEC, MODEL


class SpringForward(ModelForwardSlave):
    model, spec = MODEL, FORWARD_SPEC
