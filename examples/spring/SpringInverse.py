"""FMU ``SpringInverse``: the force that moves the mass along a desired position table."""
from _model_slaves import ModelInverseSlave
from _spring_model import INVERSE_SPEC, MODEL


class SpringInverse(ModelInverseSlave):
    model, spec = MODEL, INVERSE_SPEC
