"""Generic pythonfmu plumbing shared by the slaves in this folder (no model knowledge).

``build_fmus.py`` ships this file in every FMU's ``resources/`` next to the slave, the
``invdyn`` package and the built-in cycles; pythonfmu puts ``resources/`` first on
``sys.path``, so ``import _slave_support`` and ``import invdyn`` resolve there (unless the
host process has imported a module of that name already: Python's module cache wins).

Python's module cache is shared by every FMU in a process: the first FMU that imports
``invdyn`` binds the package to *its* extracted folder, and a host that deletes that folder
after the run (fmpy's ``simulate_fmu`` does) leaves a later FMU unable to import a submodule
not loaded yet. Each slave therefore calls :func:`bind_package` before its ``invdyn`` imports.

A slave declares ``spec`` (an :class:`invdyn.fmu_spec.FmuSpec`) and implements
:meth:`SpecSlave.initialize` and :meth:`SpecSlave.step`; :class:`SpecSlave` registers the
spec's variables, checks parameters and inputs against their ranges and turns every Python
exception into an FMI error that the host can survive.

How a Python exception reaches the host: ``build_fmus.py`` replaces pythonfmu's C++ export
library by our own (``fmi_export/``), which turns any exception escaping a slave method into
``fmi2Error`` with the traceback in the FMI log, after the messages the slave queued with
:meth:`Fmi2Slave.log`. :meth:`SpecSlave._fail` queues a one-line reason first (the FMI log
always receives errors; in a Python host with debug logging off the export layer prints them
on ``sys.stderr`` instead, once).
Messages are passed to the host's logger as an argument of a ``"%s"`` format, so they reach
it verbatim. (pythonfmu's own library returned ``fmi2Fatal``, lost the exception text,
released the slave twice and used each message as a printf format; none of that applies.)
"""
from __future__ import annotations

import os
import sys
from abc import abstractmethod
from pathlib import Path
from typing import ClassVar, Mapping

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real, String
from pythonfmu.enums import Fmi2Initial, Fmi2Status

from invdyn.fmu_spec import FmuSpec, Var

_VARIABLE_CLASSES = {"Real": Real, "Integer": Integer, "String": String}
_CASTS = {"Real": float, "Integer": int, "String": str}
_UNSET_OUTPUT = {"Real": 0.0, "Integer": 0}


def bind_package(name: str = "invdyn") -> None:
    """Let an already imported package `name`, and each of its subpackages imported so far,
    also find modules in this FMU's copy.

    pythonfmu puts the FMU's ``resources/`` on ``sys.path`` before it imports the slave;
    every ``<entry>/<name>[/<subpackage>]`` folder on ``sys.path`` that the package does not
    search yet is appended to its ``__path__`` (so the folder it was first imported from
    still wins). Subpackages matter as much as the package: a module imported lazily (say
    ``invdyn.generated.<model>``) is looked up in its subpackage's ``__path__``.
    """
    for module_name, module in list(sys.modules.items()):
        if module_name != name and not module_name.startswith(name + "."):
            continue
        path = getattr(module, "__path__", None)
        if path is None:  # a module, not a package
            continue
        relative = os.path.join(*module_name.split("."))
        for entry in sys.path:
            folder = os.path.join(entry, relative)
            if folder not in path and os.path.isfile(os.path.join(folder, "__init__.py")):
                path.append(folder)


def _register(slave: Fmi2Slave, var: Var) -> None:
    cls = _VARIABLE_CLASSES[var.type]
    slave.register_variable(cls(
        var.name,
        causality=Fmi2Causality[var.causality],
        variability=Fmi2Variability[var.variability],
        initial=Fmi2Initial[var.initial] if var.initial else None,
        description=var.description,
    ))


class SpecSlave(Fmi2Slave):
    """A co-simulation slave whose variables are the rows of ``spec``.

    Every variable is an attribute of the slave with the variable's name. Parameters and
    inputs start at their spec start values; outputs are 0 until :meth:`initialize` sets them.
    """

    spec: ClassVar[FmuSpec]

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.description = self.spec.description
        self.start_time = 0.0
        self.stop_time = None        # [s] the host's, if it gave one
        self._initialized = False
        for var in self.spec.variables:
            if hasattr(self, var.name):
                raise AttributeError(f"variable {var.name!r} collides with an attribute of the slave")
            start = _UNSET_OUTPUT[var.type] if var.causality == "output" else var.start
            setattr(self, var.name, start)
            _register(self, var)

    # ---------------------------------------------------------------- what a slave writes

    @abstractmethod
    def initialize(self, parameters: Mapping[str, object]) -> None:
        """Set up the model from the checked `parameters` (name -> value, FMU units) and set
        the outputs at ``self.start_time`` with :meth:`set_outputs`."""

    @abstractmethod
    def step(self, t: float, h: float) -> None:
        """Advance from `t` by `h` [s] with the inputs (attributes) held; set the outputs
        at ``t + h`` with :meth:`set_outputs`."""

    # ---------------------------------------------------------------- helpers for slaves

    def resource_path(self, *parts: str) -> Path:
        """A path inside the FMU's extracted ``resources/`` folder."""
        return Path(self.resources, *parts)

    def report(self, message: str) -> None:
        """Log an informational message to the host (shown when debug logging is on)."""
        self.log(message, Fmi2Status.ok)

    def warn(self, message: str) -> None:
        """Log a warning to the host (shown with debug logging off too)."""
        self.log(message, Fmi2Status.warning)

    def set_outputs(self, values: Mapping[str, object]) -> None:
        """Set every output of the spec from `values` (name -> value; extra keys ignored)."""
        for var in self.spec.outputs:
            setattr(self, var.name, _CASTS[var.type](values[var.name]))

    # ---------------------------------------------------------------- FMI calls

    def setup_experiment(self, start_time, stop_time, tolerance):
        self.start_time = float(start_time)
        self.stop_time = None if stop_time is None else float(stop_time)

    def exit_initialization_mode(self):
        try:
            parameters = {var.name: getattr(self, var.name) for var in self.spec.parameters}
            for var in self.spec.parameters:
                var.check(parameters[var.name])
            self.initialize(parameters)
            self._initialized = True
        except Exception as exc:  # every failure goes to the host as an FMI error
            self._fail("fmi2ExitInitializationMode", exc)

    def do_step(self, current_time, step_size):
        try:
            if not self._initialized:
                raise RuntimeError("not initialised (fmi2ExitInitializationMode failed or was not called)")
            for var in self.spec.inputs:
                var.check(getattr(self, var.name))
            self.step(current_time, step_size)
        except Exception as exc:
            self._fail(f"fmi2DoStep at t = {current_time:g} s", exc)
        return True

    def _fail(self, where: str, exc: Exception):
        """Log the reason as an FMI error and hand the exception on (it becomes fmi2Error)."""
        reason = f"{self.spec.model_identifier} {self.instance_name!r}: {where} failed: {exc}"
        if not isinstance(exc, ValueError):  # a bug rather than bad user input: say what kind
            reason += f" ({type(exc).__name__})"
        self.log(reason, Fmi2Status.error)      # the export layer prints it where no logger gets it
        raise exc
