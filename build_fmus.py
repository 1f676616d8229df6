"""Build every FMU in ``fmu_src/`` into ``dist/fmus/<ModelIdentifier>.fmu``.

Usage::

    python build_fmus.py [--out dist/fmus]

Each ``fmu_src/*.py`` whose name does not start with ``_`` is one FMU. The FMU carries, in
its ``resources/`` folder (which pythonfmu puts first on ``sys.path``): the slave, the
shared ``fmu_src/_*.py`` plumbing, the ``invdyn`` package and the built-in drive cycles
(``resources/cycles/*.csv``), so that it runs with only numpy, scipy and numba installed.

pythonfmu's ``modelDescription.xml`` is incomplete (no ``InitialUnknowns``, no units, no
ranges, 16-digit start values that do not round-trip); :func:`complete_model_description`
rewrites it from the variable tables in :mod:`invdyn.fmu_spec`, after checking that the slave
registered exactly the variables of its table. Every FMU built must pass
``fmpy.validation.validate_fmu``.

pythonfmu's Linux binary loads only inside a Python process and aborts at exit once scipy
was imported (``../shared/DESIGN.md``). On Linux it is replaced by our own FMI 2.0 export
layer (``fmi_export/``), compiled here with the machine's C compiler (``$CC``, else ``cc``):
it runs the same slave in any FMI 2.0 host, C tools included. In a host without Python it
looks for one in the order of :data:`PYTHON_DISCOVERY` (the host's own, ``INVDYN_FMU_PYTHON``,
the Python recorded at build time -- ``--python``, default: the Python running this script --,
``python3`` on ``PATH``), checks each with ``fmi_export/python_probe.py`` in a subprocess and
starts the first that fits; ``resources/python_runtime.txt`` in each FMU says all of it.

Every FMU also carries numba's cache of the package's compiled code (:data:`PRECOMPILE`),
compiled here by the recorded Python in the FMU's own copy of the package.
"""
from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
import pickle
import platform
import shutil
import subprocess
import sys
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path
from xml.etree import ElementTree as ET

ROOT = Path(__file__).resolve().parent
FMU_SRC = ROOT / "fmu_src"
PACKAGE = ROOT / "src" / "invdyn"
CYCLES = ROOT / "cycles"
DEFAULT_OUT = ROOT / "dist" / "fmus"
EXPORT_LAYER = ROOT / "fmi_export"

if str(PACKAGE.parent) not in sys.path:  # run from a source tree that is not installed
    sys.path.insert(0, str(PACKAGE.parent))

from invdyn.fmu_spec import BASE_UNITS, SI_UNITS, FmuSpec  # noqa: E402
from invdyn.registry import REGISTRY, SPECS  # noqa: E402

MODEL_DESCRIPTION = "modelDescription.xml"

#: The statement that compiles every numba kernel of the package's FMUs: each registry entry's
#: ``precompile`` (SP and FP: the hybrid inverse, the implicit driver and the forward step).
#: numba keys its on-disk cache (``__pycache__/*.nbi``, ``*.nbc`` next to the source) by the
#: source's content hash and the CPU, not by path or time, so the cache compiled at build time in
#: the FMU's copy of the package stays valid wherever a host extracts the FMU: on a CPU like the
#: build machine's, the first instantiation loads a kernel (~0.2 s) instead of compiling it
#: (~9 s). Elsewhere numba compiles once and caches in the extracted folder. Every FMU carries the
#: whole cache, whatever its own slave runs: a host that loads several FMUs in one process runs
#: them all on the package copy it imported first (Python's module cache), and that copy must
#: not lack the others' kernels. The package copies are the same, so it is compiled once per build.
PRECOMPILE = "; ".join(e.precompile for e in REGISTRY.values() if e.precompile)
#: (the package copy's content, the Python) -> numba's cache files and their target, per build
_COMPILED: dict = {}


# --------------------------------------------------------------------------- discovery

def discover(src_dir: Path = FMU_SRC) -> list[Path]:
    """The slave scripts in `src_dir`: ``*.py`` not starting with ``_``, sorted."""
    return sorted(p for p in Path(src_dir).glob("*.py") if not p.name.startswith("_"))


def support_files(src_dir: Path = FMU_SRC) -> list[Path]:
    """The shared plumbing in `src_dir` shipped with every FMU: ``_*.py``."""
    return sorted(p for p in Path(src_dir).glob("_*.py") if p.name != "__init__.py")


def _shipped_support(src_dir: Path) -> list[Path]:
    """The support files of `src_dir`, and for a folder of your own also ``fmu_src/``'s
    (the generic slaves and their plumbing) where `src_dir` has no file of that name."""
    own = support_files(src_dir)
    if Path(src_dir).resolve() == FMU_SRC.resolve():
        return own
    names = {p.name for p in own}
    return own + [p for p in support_files(FMU_SRC) if p.name not in names]


#: Specs of the slaves outside ``invdyn.registry.SPECS`` (models of your own) built in this
#: process, for the SSP and cross-check steps; kept here, not in the package's catalogue
_OWN_SPECS: dict[str, FmuSpec] = {}


def spec_of(model_identifier: str) -> FmuSpec:
    """The spec of a built FMU: the package's catalogue, else a slave of your own built here."""
    spec = SPECS.get(model_identifier) or _OWN_SPECS.get(model_identifier)
    if spec is None:
        raise KeyError(f"no spec for {model_identifier!r}: neither in invdyn.registry.SPECS nor built here")
    return spec


def _register_slave_spec(script: Path, model_identifier: str) -> FmuSpec:
    """A slave outside ``invdyn.registry.SPECS`` (a model of your own) carries its spec as the
    class attribute ``spec``; :func:`spec_of` finds it for the rest of this process."""
    import importlib.util

    module_spec = importlib.util.spec_from_file_location(f"_slave_{model_identifier}", script)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    spec = getattr(getattr(module, model_identifier, None), "spec", None)
    if not isinstance(spec, FmuSpec):
        raise KeyError(f"{script.name}: no variable table for model {model_identifier!r}: neither in "
                       f"invdyn.registry.SPECS nor a `spec` attribute of the slave class")
    _OWN_SPECS[model_identifier] = spec
    return spec


# --------------------------------------------------------------------------- building

@contextmanager
def _restored_imports(src_dir: Path, package_parent: Path):
    """Put `src_dir` and `package_parent` first on ``sys.path`` for the build, then undo what
    pythonfmu's builder leaves behind.

    The builder imports the slave module and its ``fmu_src/`` siblings with a plain import
    (so a module of that name already loaded, e.g. by an FMU run in this process, would be
    used instead of ``fmu_src/``) and leaves them in ``sys.modules`` and ``fmu_src/`` on
    ``sys.path`` (so a later in-process load of the FMU would use them instead of the files
    in the FMU's ``resources/``). Those modules are forgotten before and after the build.
    """
    stems = [path.stem for path in (*Path(src_dir).glob("*.py"), *FMU_SRC.glob("_*.py"))]
    saved_path = list(sys.path)
    for stem in stems:
        sys.modules.pop(stem, None)
    sys.path[:0] = [str(src_dir), str(FMU_SRC), str(package_parent)]   # fmu_src/: the generic slaves
    try:
        yield
    finally:
        sys.path[:] = saved_path
        for stem in stems:
            sys.modules.pop(stem, None)


def build_fmu(script: Path, out_dir: Path = DEFAULT_OUT, *, package_dir: Path = PACKAGE,
              cycles_dir: Path = CYCLES, python: str | Path | None = None) -> Path:
    """Build one FMU from the slave `script` into `out_dir` and complete its description.

    Parameters
    ----------
    script
        A slave in ``fmu_src/``; its class name is the model identifier.
    out_dir
        Destination folder (created if missing).
    package_dir
        The ``invdyn`` package folder shipped in ``resources/invdyn``.
    cycles_dir
        Folder whose ``*.csv`` files become ``resources/cycles``.
    python
        Python executable (of an environment with numpy, scipy and numba) that the FMU starts in a
        host without Python; default: the running one (``sys.executable``).

    Returns
    -------
    Path
        ``out_dir/<ModelIdentifier>.fmu``.
    """
    from pythonfmu.builder import FmuBuilder

    script = Path(script).resolve()
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="invdyn_fmu_") as stage:
        cycles = Path(stage) / "cycles"
        cycles.mkdir()
        csvs = sorted(Path(cycles_dir).glob("*.csv"))
        if not csvs:
            raise FileNotFoundError(f"no drive cycles (*.csv) in {cycles_dir}")
        for data in [*csvs, *Path(cycles_dir).glob("README.md")]:  # with their provenance
            shutil.copy2(data, cycles)
        project_files = [Path(package_dir).resolve(), cycles, *_shipped_support(script.parent)]
        with _restored_imports(script.parent, Path(package_dir).resolve().parent):
            fmu = Path(FmuBuilder.build_FMU(script, dest=out_dir, project_files=project_files))
            spec = SPECS.get(fmu.stem) or _register_slave_spec(script, fmu.stem)
    _rewrite_fmu(fmu, spec, script.stem, python_runtime(python), Path(package_dir).resolve())
    return fmu


def build_all(out_dir: Path = DEFAULT_OUT, *, src_dir: Path = FMU_SRC, package_dir: Path = PACKAGE,
              cycles_dir: Path = CYCLES, python: str | Path | None = None) -> dict[str, Path]:
    """Build every FMU in `src_dir`: model identifier -> path of the ``.fmu``."""
    built = {}
    for script in discover(src_dir):
        fmu = build_fmu(script, out_dir, package_dir=package_dir, cycles_dir=cycles_dir, python=python)
        built[fmu.stem] = fmu
    return built


# --------------------------------------------------------------------------- FMI export layer

#: What the FMUs import at run time on the target machine, with the minimum versions (those of
#: pyproject.toml): the one statement of the runtime needs, in python_runtime.txt, in each FMU's
#: documentation, in the build's checks, in the export layer's check of each candidate Python
#: and (a test keeps it so) in the README.
RUNTIME_PACKAGES = {"numpy": "1.24", "scipy": "1.10", "numba": "0.59"}

#: The CPython versions (lowest, highest) an FMU runs on, whichever it was built with: the export
#: layer resolves only stable-ABI symbols of libpython, so one binary serves them all; the lower end
#: is pyproject's ``requires-python``, the upper the newest version tested (README).
PYTHON_VERSIONS = ("3.10", "3.13")

#: Where an FMU looks for its Python on the target machine, in this order; the first that fits
#: runs it (``choose_python`` in ``fmi_export/fmi2_export.c``; python_runtime.txt and the README).
PYTHON_DISCOVERY = (
    "the host's own Python, if the host process has one (a Python host such as fmpy, or another "
    "FMU started it)",
    "$INVDYN_FMU_PYTHON (the python executable of an environment; its libpython is found from it)",
    "the Python recorded at build time, if it still exists",
    "the first python3 on $PATH",
)

#: The check of a candidate Python, run as a subprocess by the export layer and by this build.
PYTHON_PROBE = EXPORT_LAYER / "python_probe.py"


def runtime_needs() -> str:
    """``numpy >= 1.24, scipy >= 1.10 and numba >= 0.59``: the packages the FMUs import."""
    items = [f"{name} >= {version}" for name, version in RUNTIME_PACKAGES.items()]
    return ", ".join(items[:-1]) + " and " + items[-1]


def python_support() -> str:
    """``CPython 3.10 to 3.13 (64-bit Linux, as a shared library libpython3.X.so)``."""
    low, high = PYTHON_VERSIONS
    return f"CPython {low} to {high} (64-bit Linux, as a shared library libpython3.X.so)"


def _probe_arguments() -> list[str]:
    """The probe's arguments: ``3.10-3.13`` and ``numpy>=1.24 scipy>=1.10 numba>=0.59``."""
    return ["-".join(PYTHON_VERSIONS), " ".join(f"{n}>={v}" for n, v in RUNTIME_PACKAGES.items())]


@functools.lru_cache(maxsize=None)  # one probe per build, not one per FMU
def python_runtime(python: str | Path | None = None) -> dict:
    """What an FMU built now records about the Python it starts in a host without Python.

    The Python is checked by the export layer's own probe (``fmi_export/python_probe.py``), as
    the target machine will check it.

    Parameters
    ----------
    python
        Python executable; default ``sys.executable``. Its environment needs :data:`RUNTIME_PACKAGES`.

    Returns
    -------
    dict
        ``python`` (executable), ``libpython`` (shared library), ``version``, ``prefix``,
        ``base_prefix``, ``packages`` (module -> version).
    """
    exe = str(Path(python) if python else Path(sys.executable))
    try:
        proc = subprocess.run([exe, "-I", str(PYTHON_PROBE), *_probe_arguments()], capture_output=True,
                              text=True, timeout=120)
    except OSError as exc:
        raise RuntimeError(f"cannot run the Python {exe}: {exc}") from None
    facts: dict = {"packages": {}}
    rejects, install = [], None
    for line in proc.stdout.splitlines():
        key, _, value = line.partition(" ")
        if key == "package":
            name, _, version = value.partition(" ")
            facts["packages"][name] = None if version == "-" else version
        elif key == "reject":
            rejects.append(value)
        elif key == "install":
            install = value
        elif key in ("executable", "version", "libpython", "prefix", "base_prefix"):
            facts[key] = value
    if "fit" not in proc.stdout.splitlines():
        reason = "; ".join(rejects) or proc.stderr.strip()[-2000:] or f"exit status {proc.returncode}"
        raise RuntimeError(f"the Python {exe} cannot run the FMUs ({python_support()} with "
                           f"{runtime_needs()}): {reason}" + (f"\ninstall with: {install}" if install else ""))
    facts["python"] = exe  # as given: a venv's python is found through its pyvenv.cfg
    return facts


def c_compiler() -> str:
    """The C compiler: ``$CC``, else ``cc`` or ``gcc`` on the ``PATH``."""
    for candidate in (os.environ.get("CC"), "cc", "gcc"):
        if candidate and shutil.which(candidate.split()[0]):
            return candidate
    raise RuntimeError("no C compiler found (set CC): the FMI export layer in fmi_export/ is C")


def _c_string(text: str) -> str:
    """`text` as a C string literal (UTF-8 bytes; octal escapes where needed)."""
    out = []
    for byte in text.encode("utf-8"):
        char = chr(byte)
        if char == "\n":
            out.append('\\n" \\\n"')  # a line break continues the #define
        elif char in '"\\?':
            out.append("\\" + char)
        elif 32 <= byte < 127:
            out.append(char)
        else:
            out.append(f"\\{byte:03o}")
    return '"' + "".join(out) + '"'


def compile_export_layer(model_identifier: str, guid: str, slave_module: str, runtime: dict,
                         out: Path) -> Path:
    """Compile ``fmi_export/fmi2_export.c`` for one FMU into the shared library `out`.

    Parameters
    ----------
    model_identifier
        FMI model identifier; also the name of the slave class.
    guid
        The FMU's GUID: ``fmi2Instantiate`` refuses any other.
    slave_module
        Module in ``resources/`` that defines the slave class.
    runtime
        :func:`python_runtime` of the Python to start in a host without Python.
    out
        The ``.so`` to write.
    """
    defines = {
        "MODEL_IDENTIFIER": model_identifier, "MODEL_GUID": guid, "SLAVE_MODULE": slave_module,
        "SLAVE_CLASS": model_identifier, "DEFAULT_PYTHON": runtime["python"],
        "PYTHON_VERSIONS": _probe_arguments()[0], "PYTHON_SUPPORT": python_support(),
        "RUNTIME_NEEDS": _probe_arguments()[1],
        "PROBE_SOURCE": PYTHON_PROBE.read_text(encoding="utf-8"),
        "BRIDGE_SOURCE": (EXPORT_LAYER / "fmi2_bridge.py").read_text(encoding="utf-8"),
    }
    with tempfile.TemporaryDirectory(prefix="invdyn_fmi2_") as stage:
        header = Path(stage) / "fmi2_build.h"
        header.write_text("/* written by build_fmus.py */\n" + "".join(
            f"#define {name} {_c_string(value)}\n" for name, value in defines.items()))
        command = [*c_compiler().split(), "-shared", "-fPIC", "-O2", "-std=c99", "-Wall", "-Wextra",
                   "-fvisibility=hidden", f"-I{stage}", f"-I{EXPORT_LAYER / 'fmi2'}",
                   str(EXPORT_LAYER / "fmi2_export.c"), "-o", str(out),
                   "-Wl,-z,nodelete", "-Wl,--no-undefined", "-ldl", "-lpthread"]
        proc = subprocess.run(command, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the FMI export layer failed:\n{' '.join(command)}\n{proc.stderr}")
        if proc.stderr.strip():  # it compiles without warnings with gcc 12: show any other
            print(f"{model_identifier}: compiler warnings:\n{proc.stderr}", file=sys.stderr)
    return out


def _runtime_note(runtime: dict, numba_target: dict | None = None) -> str:
    """``resources/python_runtime.txt``: what the target machine needs and how the FMU finds it."""
    packages = ", ".join(f"{m} {v}" for m, v in runtime["packages"].items())
    order = []
    for i, where in enumerate(PYTHON_DISCOVERY, 1):
        order.append(f"  {i}. {where}")
        if "recorded" in where:
            order += [f"       python     {runtime['python']}", f"       libpython  {runtime['libpython']}",
                      f"       version    Python {runtime['version']}; {packages}"]
    text = (
        "What this FMU needs on the target machine, and how it finds it (written by build_fmus.py)\n\n"
        f"Needs: {python_support()} with {runtime_needs()}.\n"
        "The FMU carries everything else (invdyn, pythonfmu's Python part, the drive cycles).\n\n"
        "Where it looks for Python, in this order; each candidate is checked in a subprocess first\n"
        "(version, libpython, the packages importable; a fit verdict is kept in\n"
        "$XDG_CACHE_HOME/invdyn/probe until the interpreter or a needed package changes) and the\n"
        "first that fits runs the FMU:\n"
        + "\n".join(order) + "\n"
        "If none fits, fmi2Instantiate returns NULL after logging (fmi2Error) each candidate, why it\n"
        "was rejected and the command that installs what is missing. Expert override:\n"
        "INVDYN_FMU_LIBPYTHON=<libpython3.X.so> replaces the libpython found for the chosen Python.\n"
    )
    if numba_target:
        text += (
            "\nCompiled code: the FMU ships numba's cache for numba {numba}, CPython {python}, CPU {cpu}.\n"
            "With another numba version, CPython version or CPU it says so once (fmi2Warning) and numba\n"
            "compiles into $XDG_CACHE_HOME/invdyn/numba/<GUID> (default ~/.cache/invdyn/numba/<GUID>),\n"
            "which every later run on that machine loads: only the first run pays for the compilation.\n"
        ).format(**numba_target)
    return text


# --------------------------------------------------------------------------- modelDescription.xml

def _number(value) -> str:
    """A float as the shortest text that reads back to the same double."""
    return repr(float(value))


def _unit_definitions(spec: FmuSpec) -> ET.Element:
    defs = ET.Element("UnitDefinitions")
    for name in spec.units:
        unit = ET.SubElement(defs, "Unit", name=name)
        exponents = SI_UNITS[name]
        ET.SubElement(unit, "BaseUnit", {b: str(exponents[b]) for b in BASE_UNITS if exponents.get(b)})
    return defs


def _type_attributes(var) -> dict[str, str]:
    """Attributes of the Real/Integer/String element, in schema order."""
    attrib = {}
    if var.unit is not None:
        attrib["unit"] = var.unit
    if var.type == "Real":
        fmt = _number
    elif var.type == "Integer":
        fmt = lambda x: str(int(x))  # noqa: E731
    else:
        fmt = str
    if var.min is not None:
        attrib["min"] = fmt(var.min)
    if var.max is not None:
        attrib["max"] = fmt(var.max)
    if var.start is not None:
        attrib["start"] = fmt(var.start)
    return attrib


def complete_model_description(root: ET.Element, spec: FmuSpec) -> None:
    """Rewrite pythonfmu's description `root` in place from `spec`.

    Sets the model description, ``canHandleVariableCommunicationStepSize``, the
    ``UnitDefinitions``, every variable's description, unit, range and start value, the
    ``DefaultExperiment`` and the ``ModelStructure`` (``Outputs`` and ``InitialUnknowns``).

    Raises
    ------
    ValueError
        If the slave's variables differ from `spec` (names, order, causality, variability,
        type or value reference).
    """
    model = spec.model_identifier
    cs = root.find("CoSimulation")
    if cs is None or cs.get("modelIdentifier") != model:
        raise ValueError(f"{model}: modelDescription.xml has no CoSimulation for {model}")
    root.set("description", spec.description)
    cs.set("canHandleVariableCommunicationStepSize", "true")

    variables = root.find("ModelVariables")
    svs = list(variables)
    found = [sv.get("name") for sv in svs]
    expected = [v.name for v in spec.variables]
    if found != expected:
        raise ValueError(f"{model}: the slave registers {found}, the spec table lists {expected}")
    for i, (sv, var) in enumerate(zip(svs, spec.variables)):
        typed = list(sv)
        checks = {
            "valueReference": (sv.get("valueReference"), str(i)),
            "causality": (sv.get("causality"), var.causality),
            "variability": (sv.get("variability"), var.variability),
            "initial": (sv.get("initial"), var.initial),
            "type": (typed[0].tag if len(typed) == 1 else None, var.type),
        }
        for what, (got, want) in checks.items():
            if got != want:
                raise ValueError(f"{model}.{var.name}: {what} is {got!r} in the slave, {want!r} in the spec")
        sv.set("description", var.description)
        typed[0].attrib.clear()
        typed[0].attrib.update(_type_attributes(var))

    for tag in ("UnitDefinitions", "DefaultExperiment", "ModelStructure"):
        for old in root.findall(tag):
            root.remove(old)
    root.insert(list(root).index(cs) + 1, _unit_definitions(spec))
    start, stop, step = spec.default_experiment
    root.insert(list(root).index(variables), ET.Element(
        "DefaultExperiment", startTime=_number(start), stopTime=_number(stop), stepSize=_number(step)))

    structure = ET.SubElement(root, "ModelStructure")
    index = {var.name: str(i + 1) for i, var in enumerate(spec.variables)}
    outputs = ET.SubElement(structure, "Outputs")
    for var in spec.outputs:
        # No output depends directly on an input: a SpecSlave sets its outputs only at
        # initialisation and in fmi2DoStep, so setting an input changes no output before
        # the next step (dependencies="" says so; omitting it would mean "on every input").
        ET.SubElement(outputs, "Unknown", index=index[var.name], dependencies="")
    initial = ET.SubElement(structure, "InitialUnknowns")
    for var in spec.outputs:
        if var.initial in ("approx", "calculated"):
            ET.SubElement(initial, "Unknown", index=index[var.name])


def _rewrite_fmu(fmu: Path, spec: FmuSpec, slave_module: str, runtime: dict, package_dir: Path) -> None:
    """Complete ``modelDescription.xml`` inside the zip `fmu`, on Linux replace pythonfmu's
    binary by the export layer compiled for this FMU, and add numba's cache (:data:`PRECOMPILE`)."""
    with zipfile.ZipFile(fmu) as zf:
        entries = {info.filename: zf.read(info) for info in zf.infolist()}
    if MODEL_DESCRIPTION not in entries:
        raise ValueError(f"{fmu}: no {MODEL_DESCRIPTION}")
    root = ET.fromstring(entries[MODEL_DESCRIPTION])
    complete_model_description(root, spec)
    ET.indent(root)
    entries[MODEL_DESCRIPTION] = ET.tostring(root, encoding="UTF-8", xml_declaration=True)
    if platform.system() == "Linux":  # elsewhere pythonfmu's binaries stay (Python hosts only)
        # pythonfmu's Windows binary would run the slaves without the export layer's error
        # handling (it releases a failed slave twice): an FMU built here is a linux64 FMU
        for name in [n for n in entries if n.startswith("binaries/") and not n.startswith("binaries/linux64/")]:
            del entries[name]
        binary = f"binaries/linux64/{spec.model_identifier}.so"
        with tempfile.TemporaryDirectory(prefix="invdyn_so_") as stage:
            so = compile_export_layer(spec.model_identifier, root.get("guid"), slave_module, runtime,
                                      Path(stage) / "layer.so")
            entries[binary] = so.read_bytes()
    cache, numba_target = _numba_cache(entries, PRECOMPILE, runtime, package_dir)
    entries.update(cache)
    # for the export layer: is the shipped cache valid here? (fmi2_bridge.py)
    entries["resources/numba_cache.json"] = json.dumps(
        dict(numba_target, packages=[package_dir.name]), indent=1).encode()
    if platform.system() == "Linux":
        entries["resources/python_runtime.txt"] = _runtime_note(runtime, numba_target).encode()
    tmp = fmu.with_suffix(".fmu.tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    tmp.replace(fmu)


def _numba_cache(entries: dict, statement: str, runtime: dict, package_dir: Path) -> tuple[dict, dict]:
    """numba's cache files for `statement` run by the recorded Python in the FMU's resources,
    and what they are valid for (``python_probe.numba_target()`` of that Python); compiled once
    for the same package copy (every file in a folder of ``resources/``) and Python."""
    key = (statement, runtime["python"], hashlib.sha256(b"".join(
        name.encode() + b"\0" + data for name, data in sorted(entries.items())
        if name.startswith("resources/") and name.count("/") > 1 and "__pycache__" not in name)).hexdigest())
    if key not in _COMPILED:
        with _build_lock(package_dir):
            _COMPILED[key] = _compile_numba_cache(entries, statement, runtime, package_dir)
    return _COMPILED[key]


@contextmanager
def _build_lock(package_dir: Path):
    """One numba compilation of a package at a time on this machine: a second build (another
    test worker, a second ``build_fmus.py``) waits, then loads what the first one compiled
    (:func:`_compile_numba_cache`) instead of compiling the same kernels again."""
    try:
        import fcntl                    # POSIX only; elsewhere builds do not wait for each other
    except ImportError:
        yield
        return
    digest = hashlib.sha256(str(package_dir).encode()).hexdigest()[:16]
    with open(Path(tempfile.gettempdir()) / f"invdyn-build-{digest}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _compile_numba_cache(entries: dict, statement: str, runtime: dict, package_dir: Path) -> tuple[dict, dict]:
    """Run `statement` in a copy of the FMU's resources whose package starts with the cache
    that `package_dir` (the package the FMU copies) already holds for its current source: numba
    loads what is there and compiles the rest. The fresh cache goes into the FMU and back into
    `package_dir` (:func:`_seed_package_cache`)."""
    prefix = f"resources/{package_dir.name}/"
    with tempfile.TemporaryDirectory(prefix="invdyn_numba_") as stage:
        resources = Path(stage) / "resources"
        for name, data in entries.items():
            if name.startswith("resources/"):
                (Path(stage) / name).parent.mkdir(parents=True, exist_ok=True)
                (Path(stage) / name).write_bytes(data)
        for path in _fresh_cache_files(package_dir):
            target = Path(stage) / prefix / path.relative_to(package_dir)
            if target.parent.parent.is_dir():   # a module folder the FMU's copy has
                target.parent.mkdir(exist_ok=True)
                shutil.copyfile(path, target)
        probe = f"import invdyn; assert invdyn.__file__.startswith({str(resources)!r}), invdyn.__file__; {statement}"
        env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "NUMBA_DISABLE_JIT")}
        proc = subprocess.run([runtime["python"], "-c", probe], cwd=resources, env=dict(env, PYTHONPATH=str(resources)),
                              capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the numba cache failed: {proc.stderr.strip()[-2000:]}")
        files = {f"resources/{path.relative_to(resources).as_posix()}": path.read_bytes()
                 for path in _fresh_cache_files(resources)}
        target = subprocess.run([runtime["python"], "-I", str(PYTHON_PROBE), "--numba-target"], env=env,
                                capture_output=True, text=True, timeout=120)
        if target.returncode != 0:
            raise RuntimeError(f"reading numba's target failed: {target.stderr.strip()[-2000:]}")
    _seed_package_cache(files, package_dir)
    return files, json.loads(target.stdout)


def _fresh_cache_files(folder: Path) -> list[Path]:
    """numba's cache files under `folder` that belong to the current source: each index
    (``__pycache__/<module>.<function>-<line>.py<version>.nbi``) whose stamp is the sha256 of
    its module's source, as numba checks it, with the data files it names. An index for an
    older source (a developer's tree) is left out; one that cannot be read this way (another
    numba's format) is kept, since numba checks it again when it loads it."""
    fresh = []
    for index in sorted(Path(folder).rglob("__pycache__/*.nbi")):
        source = index.parent.parent / (index.name.split(".")[0] + ".py")
        try:
            with open(index, "rb") as f:
                pickle.load(f)                                  # numba's version
                stamp, overloads = pickle.loads(f.read())
            names = set(overloads.values())
        except Exception:                                       # noqa: BLE001  not numba's layout here
            stamp, names = None, None
        if names is None:
            fresh += [index, *index.parent.glob(index.name[:-len(".nbi")] + ".*.nbc")]
        elif source.is_file() and stamp == hashlib.sha256(source.read_bytes()).digest():
            fresh += [index, *(index.parent / name for name in sorted(names) if (index.parent / name).is_file())]
    return fresh


def _seed_package_cache(cache: dict, package_dir: Path) -> None:
    """The same cache files into the package the FMUs were built from. A host that imported
    that package already (``invdyn fmu-run``, a test harness) runs the FMU on it, not on the
    FMU's copy (Python's module cache wins), and would otherwise compile the kernel on its
    first run; the next build starts from them. numba checks each index against the source's
    content hash, so a file that does not match its source is ignored and rewritten, never used."""
    prefix = f"resources/{package_dir.name}/"
    for name, data in cache.items():
        target = package_dir / name.removeprefix(prefix)
        partial = target.with_name(f"{target.name}.{os.getpid()}.tmp")
        try:
            target.parent.mkdir(exist_ok=True)
            partial.write_bytes(data)
            partial.replace(target)  # whole: a process loading the cache meanwhile sees old or new
        except OSError:          # a read-only install: numba compiles there on first use
            partial.unlink(missing_ok=True)
            return


# --------------------------------------------------------------------------- pairs and SSP

SSD_NS = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC_NS = "http://ssp-standard.org/SSP1/SystemStructureCommon"


def fmu_pairs(models) -> list[tuple[str, str]]:
    """(inverse, forward) model identifiers: ``<Prefix>Inverse`` with ``<Prefix>Forward``."""
    models = set(models)
    return sorted((m, m[: -len("Inverse")] + "Forward") for m in models
                  if m.endswith("Inverse") and m[: -len("Inverse")] + "Forward" in models)


def connections(inverse: str, forward: str) -> list[str]:
    """The variables that connect a pair: outputs of `inverse` named like inputs of `forward`
    (with the same type), in the forward FMU's input order."""
    outputs = {v.name: v.type for v in spec_of(inverse).outputs}
    names = [v.name for v in spec_of(forward).inputs if outputs.get(v.name) == v.type]
    if not names:
        raise ValueError(f"{inverse} has no output named like an input of {forward}")
    return names


def system_description(inverse: str, forward: str) -> ET.Element:
    """SSP 1.0 ``SystemStructure.ssd`` wiring `inverse`'s outputs to `forward`'s inputs."""
    ssd, ssc = f"{{{SSD_NS}}}", f"{{{SSC_NS}}}"
    ET.register_namespace("ssd", SSD_NS)
    ET.register_namespace("ssc", SSC_NS)
    prefix = inverse[: -len("Inverse")]
    root = ET.Element(f"{ssd}SystemStructureDescription", version="1.0", name=prefix,
                      generationTool="invdyn build_fmus.py")
    system = ET.SubElement(root, f"{ssd}System", name=prefix, description=(
        f"{inverse} drives {forward}: the inputs that the inverse simulation computes are "
        "replayed open loop into the forward simulation of the same model"))
    elements = ET.SubElement(system, f"{ssd}Elements")
    for model in (inverse, forward):
        component = ET.SubElement(elements, f"{ssd}Component", name=model,
                                  type="application/x-fmu-sharedlibrary", source=f"resources/{model}.fmu")
        connectors = ET.SubElement(component, f"{ssd}Connectors")
        for var in (*spec_of(model).inputs, *spec_of(model).outputs):
            connector = ET.SubElement(connectors, f"{ssd}Connector", name=var.name, kind=var.causality,
                                      description=var.description)
            ET.SubElement(connector, f"{ssc}{var.type}")
    wires = ET.SubElement(system, f"{ssd}Connections")
    for name in connections(inverse, forward):
        ET.SubElement(wires, f"{ssd}Connection", startElement=inverse, startConnector=name,
                      endElement=forward, endConnector=name)
    start, stop, _ = spec_of(inverse).default_experiment
    ET.SubElement(root, f"{ssd}DefaultExperiment", startTime=_number(start), stopTime=_number(stop))
    ET.indent(root)
    return root


def build_ssp(fmus: dict[str, Path], out_dir: Path) -> dict[str, Path]:
    """One SSP archive per inverse/forward pair in `fmus` (model identifier -> ``.fmu``):
    ``out_dir/<Prefix>.ssp`` with ``SystemStructure.ssd`` and both FMUs in ``resources/``.

    Returns
    -------
    dict
        Prefix -> path of the ``.ssp``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    built = {}
    for inverse, forward in fmu_pairs(fmus):
        prefix = inverse[: -len("Inverse")]
        ssd = ET.tostring(system_description(inverse, forward), encoding="UTF-8", xml_declaration=True)
        path = out_dir / f"{prefix}.ssp"
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("SystemStructure.ssd", ssd)
            for model in (inverse, forward):
                zf.write(fmus[model], f"resources/{model}.fmu")
        built[prefix] = path
    return built


# --------------------------------------------------------------------------- FMI Cross-Check

CROSS_CHECK_LIMIT = 1_000_000
"""Largest non-FMU file the FMI Cross-Check rules accept. [bytes]"""


def tool_version() -> str:
    """The invdyn version (``pyproject.toml``): the exporting tool's version."""
    import re

    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    return re.search(r'^version\s*=\s*"([^"]+)"', text, re.M).group(1)


def _csv_bytes(result) -> int:
    from fmpy.util import write_csv

    with tempfile.TemporaryDirectory() as stage:
        write_csv(Path(stage) / "x.csv", result)
        return (Path(stage) / "x.csv").stat().st_size


def _reference(fmu: Path, spec: FmuSpec, interval: float, inputs=None):
    """fmpy's result of the default experiment at communication step `interval`."""
    from fmpy import simulate_fmu

    start, stop, _ = spec.default_experiment
    return simulate_fmu(str(fmu), start_time=start, stop_time=stop, step_size=interval,
                        output_interval=interval, input=inputs,
                        output=[v.name for v in spec.outputs])


def export_cross_check(fmus: dict[str, Path], repo_dir: Path, *, tool: str = "invdyn",
                       version: str | None = None, limit: int = CROSS_CHECK_LIMIT) -> dict[str, Path]:
    """Lay `fmus` out as an exporting tool's FMI Cross-Check submission.

    ``repo_dir/fmus/2.0/cs/linux64/<tool>/<version>/<Model>/`` receives ``<Model>.fmu``,
    ``<Model>_ref.csv`` (fmpy's result of the default experiment), ``<Model>_in.csv`` for an
    FMU with inputs (the outputs of its inverse partner's reference, else the start values),
    ``<Model>_ref.opt`` and ``ReadMe.txt``. The communication step is the default step times
    the smallest power of 2 that keeps every CSV within `limit` bytes.

    Returns
    -------
    dict
        Model identifier -> its folder.
    """
    import numpy as np
    from fmpy.util import write_csv

    version = version or tool_version()
    base = Path(repo_dir) / "fmus" / "2.0" / "cs" / "linux64" / tool / version
    partner = {forward: inverse for inverse, forward in fmu_pairs(fmus)}
    order = sorted(fmus, key=lambda m: m in partner)  # the inverse references are inputs
    refs, folders = {}, {}
    for model in order:
        spec = spec_of(model)
        start, stop, step = spec.default_experiment
        # start from an estimate (about 22 characters a value) so that usually one run does
        factor = 1
        while (stop - start) / (step * factor) * 22 * (1 + len(spec.outputs)) > 0.9 * limit:
            factor *= 2
        while True:
            interval = step * factor
            inputs = None
            if spec.inputs:
                inputs = _input_table(spec, refs.get(partner.get(model)), start, stop, interval)
            result = _reference(fmus[model], spec, interval, inputs)
            sizes = [_csv_bytes(result)] + ([_csv_bytes(inputs)] if inputs is not None else [])
            if max(sizes) <= limit:
                break
            factor *= 2
        refs[model] = result
        folder = base / model
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        shutil.copy2(fmus[model], folder / f"{model}.fmu")
        write_csv(folder / f"{model}_ref.csv", result, columns=[v.name for v in spec.outputs])
        if inputs is not None:
            write_csv(folder / f"{model}_in.csv", inputs)
        (folder / f"{model}_ref.opt").write_text(
            f"StartTime, {_number(start)}\nStopTime, {_number(stop)}\nStepSize, {_number(interval)}\n"
            "RelTol, 1e-06\n")
        (folder / "ReadMe.txt").write_text(_cross_check_readme(model, spec, interval, partner.get(model)))
        folders[model] = folder
    assert all(np.all(np.isfinite(r[n])) for r in refs.values() for n in r.dtype.names[1:])
    return folders


def _input_table(spec: FmuSpec, partner_result, start: float, stop: float, interval: float):
    """Inputs of `spec` as a structured array: the partner's outputs of the same name
    (resampled at `interval`), or the start values held."""
    import numpy as np

    time = np.arange(round((stop - start) / interval) + 1) * interval + start
    dtype = [("time", np.float64)] + [(v.name, np.float64 if v.type == "Real" else np.int32)
                                      for v in spec.inputs]
    table = np.zeros(len(time), dtype=dtype)
    table["time"] = time
    for var in spec.inputs:
        if partner_result is not None and var.name in partner_result.dtype.names:
            values = np.interp(time, partner_result["time"], partner_result[var.name])
            if var.type != "Real":  # discrete: the value held since the last sample
                index = np.searchsorted(partner_result["time"], time, side="right") - 1
                values = partner_result[var.name][np.clip(index, 0, None)]
            table[var.name] = values
        else:
            table[var.name] = var.start
    return table


def _cross_check_readme(model: str, spec: FmuSpec, interval: float, partner: str | None) -> str:
    from importlib.metadata import version as installed

    inputs = ""
    if spec.inputs:
        inputs = (f"\n{model}_in.csv holds the inputs: "
                  + (f"the outputs of {partner}'s reference (Integer inputs held between samples)."
                     if partner else "their start values."))
    return (
        f"{model} (invdyn {tool_version()}): {spec.description}\n\n"
        f"Exported by invdyn's build_fmus.py (pythonfmu slaves, invdyn's own FMI 2.0 export layer).\n"
        f"{model}_ref.csv: fmpy {installed('fmpy')} over the default experiment with communication "
        f"step {_number(interval)} s (chosen to keep each CSV within 1 MB).{inputs}\n\n"
        f"The target machine needs {python_support()} with {runtime_needs()}; "
        "resources/python_runtime.txt in the FMU says where it looks for that Python (the host's "
        "own, then INVDYN_FMU_PYTHON, the Python recorded at build time, python3 on PATH).\n"
    )


# --------------------------------------------------------------------------- command line

def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help=f"destination folder (default: {DEFAULT_OUT.relative_to(ROOT)})")
    parser.add_argument("--python", default=None,
                        help="Python the FMUs start in hosts without Python (default: this one)")
    parser.add_argument("--src", type=Path, default=FMU_SRC,
                        help="folder of slave scripts (default: fmu_src/; a folder of your own model: "
                             "its _*.py files travel with its FMUs)")
    parser.add_argument("--ssp", type=Path, default=None, metavar="DIR",
                        help="also write one SSP file per inverse/forward pair into DIR")
    parser.add_argument("--cross-check", type=Path, default=None, metavar="DIR",
                        help="also lay the FMUs out in DIR as an FMI Cross-Check export")
    args = parser.parse_args(argv)

    from fmpy.validation import validate_fmu

    failed = False
    built = build_all(args.out, src_dir=args.src, python=args.python)
    for model, fmu in built.items():
        problems = validate_fmu(str(fmu))
        spec = spec_of(model)
        print(f"built {fmu} ({len(spec.parameters)} parameters, {len(spec.inputs)} inputs, "
              f"{len(spec.outputs)} outputs): " + ("valid" if not problems else "INVALID"))
        for problem in problems:
            print(f"  {problem}")
        failed = failed or bool(problems)
    if args.ssp:
        for prefix, path in build_ssp(built, args.ssp).items():
            print(f"built {path}")
    if args.cross_check:
        from fmpy.cross_check.validate_vendor_repo import validate_repo

        export_cross_check(built, args.cross_check)
        count, _, problems = validate_repo(str(args.cross_check))
        print(f"cross-check export in {args.cross_check}: {count} FMUs, {len(problems)} problems")
        for problem in problems:
            print(f"  {problem}")
        failed = failed or bool(problems)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
