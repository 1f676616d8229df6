"""Does this Python fit an invdyn FMU? The one test of it, for the export layer and the build.

``fmi2_export.c`` runs every candidate Python as a subprocess with this source *before* it
starts an interpreter in the host process (a wrong libpython in-process poisons the process)::

    python -I -c <this source> VERSIONS NEEDS

``VERSIONS`` is the supported range (``3.10-3.13``), ``NEEDS`` the packages the FMU imports
(``numpy>=1.24 scipy>=1.10 numba>=0.59``). ``build_fmus.py`` runs it the same way on the Python
it records (and with ``--numba-target`` for the cache it ships: :func:`numba_target`), and
``fmi2_bridge.py`` uses :func:`package_problems` and :func:`numba_target` in-process. The
answer is one fact a line, for a C reader::

    executable PATH            sys.executable
    version X.Y.Z              CPython's version
    libpython PATH             the shared library a C host must dlopen ("" if none)
    prefix PATH / base_prefix PATH
    package NAME VERSION       VERSION "-" where it is missing
    install COMMAND            the command that installs what is missing, into this Python
    reject REASON              one line each; no reject line means the Python fits
    fit | unfit                the verdict
    detail TEXT                tracebacks of failed imports (shown with debug logging only)
"""
import os
import shlex
import sys
import sysconfig
import traceback


def version_tuple(text):
    """``"1.26.4"`` -> ``(1, 26, 4)``; ``"2.0.0rc1"`` -> ``(2, 0, 0)``: leading digits only."""
    parts = []
    for piece in str(text).split("."):
        digits = ""
        for char in piece:
            if not char.isdigit():
                break
            digits += char
        if not digits:
            break
        parts.append(int(digits))
        if len(digits) < len(piece):
            break
    return tuple(parts)


def parse_needs(text):
    """``"numpy>=1.24 numba>=0.59"`` -> ``[("numpy", "1.24"), ("numba", "0.59")]``."""
    return [tuple(item.split(">=", 1)) if ">=" in item else (item, "0") for item in text.split()]


def libpython():
    """The shared libpython of this Python ("" if it has none): what a C host must dlopen."""
    get = sysconfig.get_config_var
    names = [get("INSTSONAME"), get("LDLIBRARY"), f"libpython{get('VERSION')}{sys.abiflags}.so.1.0",
             f"libpython{get('VERSION')}{sys.abiflags}.so"]
    dirs = [get("LIBDIR"), os.path.join(sys.base_prefix, "lib"), get("LIBPL"),
            os.path.join("/usr/lib", get("MULTIARCH") or ""), "/usr/lib", "/usr/lib64"]
    for folder in dirs:
        for name in names:
            if folder and name and ".so" in name and os.path.isfile(os.path.join(folder, name)):
                return os.path.join(folder, name)
    return ""


def package_problems(needs, do_import=True):
    """Versions found and what is wrong, for `needs` (``[(name, minimum)]``).

    Returns
    -------
    versions : dict
        name -> installed version, or None where it cannot be used.
    problems : list
        ``(name, minimum, why, detail)`` per package that is missing, too old or not
        importable; `detail` is a traceback or "".
    """
    import importlib
    import importlib.metadata
    import importlib.util

    versions, problems = {}, []
    for name, minimum in needs:
        versions[name] = None
        try:
            if do_import:
                version = getattr(importlib.import_module(name), "__version__", None)
            elif importlib.util.find_spec(name) is None:
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            else:
                version = None
            version = version or importlib.metadata.version(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                problems.append((name, minimum, "not installed", ""))
            else:  # the package is there, something it imports is not
                problems.append((name, minimum, f"cannot be imported ({exc})", traceback.format_exc()))
            continue
        except Exception as exc:  # e.g. numba built for another numpy
            why = str(exc).strip().splitlines()[-1:] or [type(exc).__name__]
            problems.append((name, minimum, f"cannot be imported ({type(exc).__name__}: {why[0]})",
                             traceback.format_exc()))
            continue
        if version_tuple(version) < version_tuple(minimum):
            problems.append((name, minimum, f"{version} is too old", ""))
        else:
            versions[name] = version
    return versions, problems


def install_command(problems, python=None):
    """The shell command that installs the packages of `problems` into `python`."""
    python = python or sys.executable
    wanted = " ".join(shlex.quote(f"{name}>={minimum}") for name, minimum, _, _ in problems)
    if any(why != "not installed" for _, _, why, _ in problems):  # there, but too old or broken
        wanted = "--upgrade " + wanted
    stdlib = sysconfig.get_path("stdlib") or ""
    managed = os.path.isfile(os.path.join(stdlib, "EXTERNALLY-MANAGED")) and sys.prefix == sys.base_prefix
    if managed:  # a distribution's Python (PEP 668): pip refuses to install into it
        env = "~/.venvs/invdyn"
        return (f"{shlex.quote(python)} -m venv {env} && {env}/bin/python -m pip install {wanted} "
                f"&& export INVDYN_FMU_PYTHON={env}/bin/python")
    return f"{shlex.quote(python)} -m pip install {wanted}"


def numba_target():
    """What numba keys its cache entries by here: its version, the CPython version (in the cache
    file names) and its code generator's target triple, CPU name and CPU features. Compared by
    fmi2_bridge.py with what build_fmus.py recorded for the cache shipped in the FMU."""
    import numba
    from numba.core.registry import cpu_target

    triple, cpu, features = cpu_target.target_context.codegen().magic_tuple()
    return {"numba": numba.__version__, "python": "%d.%d" % sys.version_info[:2],
            "triple": triple, "cpu": cpu, "features": features}


def _verdict_file(versions_text, needs_text):
    """Where a fit verdict for this interpreter and these needs is kept, or None where there is
    no such key. The key holds the interpreter (path, build, file stamp), its libpython's stamp
    and each needed package's installed metadata (dist-info path and stamp), so an upgrade, a
    removal or another interpreter at the same path probes again; found without importing any
    of the packages (their import is what the probe costs: about 0.6 s for numba)."""
    import hashlib
    import importlib.metadata

    parts = [sys.executable, sys.version, versions_text, needs_text]
    try:
        for path in (os.path.realpath(sys.executable), libpython()):
            st = os.stat(path)
            parts += [path, str(st.st_mtime_ns), str(st.st_size)]
        for name, _ in parse_needs(needs_text):
            where = getattr(importlib.metadata.distribution(name), "_path", None)
            if where is None:
                return None
            parts += [str(where), str(os.stat(where).st_mtime_ns)]
    except (OSError, importlib.metadata.PackageNotFoundError):
        return None
    home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    digest = hashlib.sha256("\0".join(parts).encode()).hexdigest()[:32]
    return os.path.join(home, "invdyn", "probe", digest + ".txt")


def main(versions_text, needs_text):
    """Print the facts and the verdict. A fit verdict is kept (:func:`_verdict_file`) and
    printed again without importing the packages; an unfit one is probed every time, so a
    fixed installation counts at once."""
    kept = _verdict_file(versions_text, needs_text)
    try:
        with open(kept, encoding="utf-8") as fh:
            sys.stdout.write(fh.read())
        sys.stdout.flush()
        return
    except (OSError, TypeError):
        pass
    lines = _probe(versions_text, needs_text)
    text = "".join(line + "\n" for line in lines)
    sys.stdout.write(text)
    sys.stdout.flush()
    if kept and lines and lines[-1] == "fit":
        try:
            os.makedirs(os.path.dirname(kept), exist_ok=True)
            partial = f"{kept}.{os.getpid()}.tmp"
            with open(partial, "w", encoding="utf-8") as fh:
                fh.write(text)
            os.replace(partial, kept)
        except OSError:          # a read-only home: probe every time
            pass


def _probe(versions_text, needs_text):
    """The facts and the verdict, one line each (the verdict last but for tracebacks)."""
    lowest, highest = (version_tuple(v) for v in versions_text.split("-"))
    facts = [("executable", sys.executable), ("version", sys.version.split()[0]),
             ("libpython", libpython()), ("prefix", sys.prefix), ("base_prefix", sys.base_prefix)]
    rejects = []
    here = sys.version_info[:2]
    if sys.implementation.name != "cpython":
        rejects.append(f"{sys.implementation.name} is not CPython")
    elif not lowest <= here <= highest:
        rejects.append(f"CPython {here[0]}.{here[1]} is not supported (the FMU supports CPython "
                       + " to ".join(versions_text.split("-")) + ")")
    elif "t" in sys.abiflags:
        rejects.append("a free-threaded CPython build is not supported")
    elif not facts[2][1]:
        rejects.append("no shared libpython found (a Python built without --enable-shared)")
    found, problems = {}, []
    if not rejects:  # packages for an interpreter that cannot run the FMU would not help
        found, problems = package_problems(parse_needs(needs_text))
    facts += [("package", f"{name} {version or '-'}") for name, version in found.items()]
    if problems:
        rejects.append("; ".join(f"{name}>={minimum} {why}" for name, minimum, why, _ in problems))
        facts.append(("install", install_command(problems)))
    facts += [("reject", why) for why in rejects]
    facts.append(("unfit" if rejects else "fit", ""))
    # last, so that a reader that keeps only the first kilobytes keeps the verdict
    facts += [("detail", line) for *_, detail in problems for line in detail.splitlines()]
    return [f"{key} {value}".rstrip().replace("\n", " ") for key, value in facts]


if __name__ == "__main__":
    if sys.argv[1:2] == ["--numba-target"]:  # build_fmus.py, for the cache it ships
        import json

        print(json.dumps(numba_target()))
    else:
        main(*sys.argv[1:3])
