"""Python half of the FMI 2.0 export layer (``fmi2_export.c`` is the C half).

``build_fmus.py`` compiles this file into the FMU's binary as a string; the C layer runs it
once per loaded binary in a private namespace (not in ``sys.modules``, so two FMUs in one
process never share it) and calls :func:`setup`, :func:`instantiate` and the methods of
:class:`Instance`. The C side passes only numbers, strings and raw addresses; value arrays
are read and written here with ctypes, so the C side needs no Python headers.

Every entry point returns an FMI status and never raises: a Python exception becomes
``fmi2Error`` with its traceback in the FMI log (see :meth:`Instance.log` for when). The FMI 2.0 co-simulation state machine is
checked here: a call in the wrong state is an ``fmi2Error`` with a message, not a crash.
"""
import ctypes
import gc
import os
import sys
import traceback
from urllib.parse import urlparse
from urllib.request import url2pathname

OK, WARNING, DISCARD, ERROR, FATAL = range(5)

# FMI 2.0 co-simulation states (FMI 2.0.4, section 4.2.4).
INSTANTIATED, INITIALIZATION_MODE, STEP_COMPLETE, TERMINATED, FAILED = (
    "instantiated", "initialization mode", "step complete", "terminated", "error")

# Where each call is allowed; fmi2Reset and fmi2FreeInstance are allowed everywhere.
ALLOWED = {
    "fmi2SetupExperiment": {INSTANTIATED},
    "fmi2EnterInitializationMode": {INSTANTIATED},
    "fmi2ExitInitializationMode": {INITIALIZATION_MODE},
    "fmi2DoStep": {STEP_COMPLETE},
    "fmi2Terminate": {STEP_COMPLETE},
    "get": {INITIALIZATION_MODE, STEP_COMPLETE, TERMINATED, FAILED},
    "set": {INSTANTIATED, INITIALIZATION_MODE, STEP_COMPLETE},
}

EVERY_STATE = {INSTANTIATED, INITIALIZATION_MODE, STEP_COMPLETE, TERMINATED, FAILED}

# ctypes element type of each FMI 2.0 value array (fmi2Boolean is an int).
C_TYPES = {"Real": ctypes.c_double, "Integer": ctypes.c_int, "Boolean": ctypes.c_int,
           "String": ctypes.c_char_p}

_log_function = None
_python_host = True  # the host is a Python program (not an interpreter that a layer started)


def setup(log_address, python_host):
    """Bind the C logging function ``void log(void *component, int status, const char
    *category, const char *message)`` at `log_address`; `python_host`: see Instance.log."""
    global _log_function, _python_host
    _log_function = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_int, ctypes.c_char_p,
                                     ctypes.c_char_p)(log_address)
    _python_host = bool(python_host)


def _resource_path(location):
    """The folder of an ``fmuResourceLocation`` URI (``file:///...`` or ``file:/...``)."""
    if not location:
        raise ValueError("fmuResourceLocation is missing: the slave lives in the FMU's resources/")
    url = urlparse(location)
    if url.scheme != "file":
        raise ValueError(f"fmuResourceLocation {location!r} is not a file URI")
    if url.netloc not in ("", "localhost"):
        raise ValueError(f"fmuResourceLocation {location!r} is not on this machine")
    return os.path.normpath(url2pathname(url.path))  # url2pathname also decodes %XX


def instantiate(component, instance_name, module_name, class_name, resource_location,
                visible, logging_on):
    """A new :class:`Instance`, or None with the reason logged."""
    instance = Instance(component, instance_name, module_name, class_name, bool(logging_on))
    try:
        instance.resources = _resource_path(resource_location)
        # pythonfmu's contract: resources/ first on sys.path (moved there, never repeated).
        if instance.resources in sys.path:
            sys.path.remove(instance.resources)
        sys.path.insert(0, instance.resources)
        module = __import__(module_name)
        instance.cls = getattr(module, class_name)
        instance.visible = bool(visible)
        instance.new_slave()
    except BaseException:
        instance.log(ERROR, f"fmi2Instantiate: could not create the slave {module_name}.{class_name}:\n"
                     + traceback.format_exc())
        return None
    return instance


class Instance:
    """One FMU instance: the pythonfmu slave object and its FMI state."""

    def __init__(self, component, name, module_name, class_name, logging_on):
        self.component = component
        self.name = name
        self.module_name = module_name
        self.class_name = class_name
        self.logging_on = logging_on
        self.categories = None      # None: all categories
        self.strings = []           # keeps the fmi2GetString results alive until the next call
        self.slave = self.vars = None
        self.state = INSTANTIATED
        self.initialised = False

    # ------------------------------------------------------------------ logging

    def log(self, status, message, category=None, stderr=True):
        """Hand `message` to the host's logger: everything while debug logging is on (debug
        messages in the categories the host asked for); with it off, warnings and errors
        only, and in a Python host not even those: they go to stderr, as with pythonfmu.
        (fmpy's logger proxy keeps one global pointer to the last Python logger it wrapped,
        which may be freed by then: calling the host's logger with logging off crashes fmpy
        processes that never asked for messages.) ``stderr=False``: not on stderr (a traceback
        after the slave's own one-line reason; the host's logger still gets it)."""
        if category is None:
            category = {WARNING: "logStatusWarning", DISCARD: "logStatusDiscard",
                        ERROR: "logStatusError", FATAL: "logStatusFatal"}.get(status, "logAll")
        if not self.logging_on and (status < WARNING or _python_host):
            if status >= WARNING and stderr:
                print(f"[{category}] {self.name}: {message}", file=sys.stderr, flush=True)
            return
        if status == OK and self.categories is not None and category not in self.categories \
                and "logAll" not in self.categories:
            return
        _log_function(self.component, int(status), category.encode("utf-8", "replace"),
                      str(message).encode("utf-8", "replace"))

    def _flush_slave_log(self):
        """Forward what the slave queued with ``Fmi2Slave.log`` and empty the queue."""
        queue = getattr(self.slave, "log_queue", None)
        while queue:
            msg = queue.pop(0)
            self.log(int(msg.status), msg.msg, msg.category)

    def _run(self, where, allowed, action, fails_instance=True):
        """Run `action()` in the states `allowed`; any exception is an fmi2Error (and puts
        the instance in the error state unless `fails_instance` is false)."""
        if self.state not in allowed:
            self.log(ERROR, f"{where} is not allowed in state '{self.state}' "
                     f"(allowed in: {', '.join(sorted(allowed))})")
            return ERROR
        try:
            status = action()
            return OK if status is None else status
        except BaseException:
            queue = getattr(self.slave, "log_queue", None) or ()
            explained = any(int(msg.status) >= ERROR for msg in queue)
            self._flush_slave_log()  # the slave's own account of the failure comes first
            # on stderr (a Python host, logging off) the slave's one-line reason is enough; the
            # logger gets the traceback too (debug logging on, or a C host)
            self.log(ERROR, f"{where} failed:\n" + traceback.format_exc(), stderr=not explained)
            if fails_instance:
                self.state = FAILED
            return ERROR
        finally:
            self._flush_slave_log()

    # ------------------------------------------------------------------ life cycle

    def new_slave(self):
        self._release_slave()  # fmi2Reset: the old one goes as at fmi2FreeInstance
        self.slave = self.cls(instance_name=self.name, resources=self.resources, visible=self.visible)
        self.vars = self.slave.vars
        self.state = INSTANTIATED

    def set_debug_logging(self, logging_on, categories_address, n_categories):
        def action():
            self.logging_on = bool(logging_on)
            names = (ctypes.c_char_p * n_categories).from_address(categories_address) if n_categories else []
            categories = [c.decode("utf-8", "replace") for c in names if c]
            known = set(getattr(self.slave, "log_categories", {})) | {"logAll"}
            unknown = [c for c in categories if c not in known]
            if unknown:
                raise ValueError(f"unknown log categories {unknown}; known: {sorted(known)}")
            self.categories = set(categories) if categories else None
        return self._run("fmi2SetDebugLogging", EVERY_STATE, action, fails_instance=False)

    def setup_experiment(self, tolerance_defined, tolerance, start_time, stop_time_defined, stop_time):
        return self._run("fmi2SetupExperiment", ALLOWED["fmi2SetupExperiment"], lambda: self.slave.setup_experiment(
            start_time, stop_time if stop_time_defined else None, tolerance if tolerance_defined else None))

    def enter_initialization_mode(self):
        def action():
            self.slave.enter_initialization_mode()
            self.state = INITIALIZATION_MODE
        return self._run("fmi2EnterInitializationMode", ALLOWED["fmi2EnterInitializationMode"], action)

    def exit_initialization_mode(self):
        self.initialised = True  # from now on there may be results to collect at free
        def action():
            self.slave.exit_initialization_mode()
            self.state = STEP_COMPLETE
        return self._run("fmi2ExitInitializationMode", ALLOWED["fmi2ExitInitializationMode"], action)

    def do_step(self, current_time, step_size, no_set_prior_state):
        def action():
            if not step_size > 0.0:
                raise ValueError(f"communicationStepSize = {step_size} must be > 0")
            # pythonfmu's contract: do_step returns False when it cannot complete the step.
            return OK if self.slave.do_step(current_time, step_size) else DISCARD
        return self._run(f"fmi2DoStep at t = {current_time!r} s", ALLOWED["fmi2DoStep"], action)

    def terminate(self):
        def action():
            self.slave.terminate()
            self.state = TERMINATED
        return self._run("fmi2Terminate", ALLOWED["fmi2Terminate"], action)

    def reset(self):
        """Back to the instantiated state with a new slave object (as pythonfmu does)."""
        return self._run("fmi2Reset", EVERY_STATE, self.new_slave)

    def _release_slave(self):
        """pythonfmu's getters and setters close over their variable and the slave (reference
        cycles): break them, so the slave is freed now and not at some later collection."""
        for var in (self.vars or {}).values():
            var.getter = var.setter = None
        self.slave = self.vars = None

    def free(self):
        self._flush_slave_log()
        self._release_slave()
        # A model's results may sit in reference cycles (big numpy arrays that the collector's
        # object counts do not see): collect now, so that memory does not grow with each
        # instantiate/free cycle until some later collection. Only after an initialisation:
        # a full collection costs ~10 ms with numpy and scipy loaded.
        if self.initialised:
            gc.collect()

    # ------------------------------------------------------------------ values

    def _variable(self, vr, kind):
        var = self.vars.get(vr)
        if var is None:
            raise ValueError(f"no variable has value reference {vr}")
        if type(var).__name__ != kind:
            raise TypeError(f"variable {var.name!r} (value reference {vr}) is a "
                            f"{type(var).__name__}, not a {kind}")
        return var

    def _check_settable(self, var):
        """FMI 2.0 rules (section 2.2.7): which variables a host may set in which state."""
        # FMI defaults where the slave left them out: local, continuous
        causality = var.causality.name if var.causality is not None else "local"
        variability = var.variability.name if var.variability is not None else "continuous"
        if variability == "constant" or causality not in ("parameter", "input") or var.setter is None:
            raise ValueError(f"variable {var.name!r} ({causality}, {variability}) cannot be set")
        if self.state == STEP_COMPLETE and causality == "parameter" and variability != "tunable":
            raise ValueError(f"parameter {var.name!r} is {variability}: it can only be set before "
                             "fmi2ExitInitializationMode")

    def get(self, kind, vr_address, nvr, value_address):
        def action():
            vrs = (ctypes.c_uint * nvr).from_address(vr_address)
            values = (C_TYPES[kind] * nvr).from_address(value_address)
            if kind == "String":
                self.strings = []
            for i in range(nvr):
                var = self._variable(vrs[i], kind)
                value = var.getter()
                if kind == "Real":
                    values[i] = float(value)
                elif kind == "String":
                    self.strings.append(str(value).encode("utf-8"))
                    values[i] = self.strings[-1]
                else:
                    values[i] = int(value)
        return self._run(f"fmi2Get{kind}", ALLOWED["get"], action)

    def set(self, kind, vr_address, nvr, value_address):
        def action():
            vrs = (ctypes.c_uint * nvr).from_address(vr_address)
            values = (C_TYPES[kind] * nvr).from_address(value_address)
            for i in range(nvr):
                var = self._variable(vrs[i], kind)
                self._check_settable(var)
                value = values[i]
                if kind == "String":
                    if value is None:
                        raise ValueError(f"NULL string for variable {var.name!r}")
                    value = value.decode("utf-8")
                elif kind == "Boolean":
                    value = bool(value)
                var.setter(value)
        return self._run(f"fmi2Set{kind}", ALLOWED["set"], action)
