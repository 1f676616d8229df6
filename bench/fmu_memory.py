"""Benchmark: resident memory of a process that initialises an inverse FMU again and again.

Each cycle instantiates the FMU through fmpy (``FMU2Slave``), initialises it on a full cycle
(the whole inverse simulation runs in ``fmi2ExitInitializationMode``), takes ten steps,
terminates and frees it; the resident set size is read after cycles 20, 50, 100, 150 and the
last. The growth from cycle 20 on (the first cycles load the package, numba's cache and the
allocator's pools) is what a host that runs many simulations in one process sees.

Usage (from the project root, the FMUs built by ``python build_fmus.py``)::

    .venv/bin/python bench/fmu_memory.py [--cycles 200] [--only StiffPowertrainInverse ...]

Writes bench/results/memory.json (``bench/benchmark.py`` reads it for the targets table).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FMU_DIR = ROOT / "dist" / "fmus"
RESULTS = ROOT / "bench" / "results"
FMUS = ("StiffPowertrainInverse", "FlexiblePowertrainInverse")
MARKS = (20, 50, 100, 150)


def _worker(name: str, cycles: int) -> dict:
    """In a fresh process: the RSS [MB] after each mark."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    path = FMU_DIR / f"{name}.fmu"
    md = read_model_description(str(path))
    unzipped = extract(str(path))

    def rss_mb():
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    marks = {}
    try:
        for i in range(1, cycles + 1):
            fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipped, modelIdentifier=md.coSimulation.modelIdentifier,
                            instanceName="memory")
            fmu.instantiate()
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
            for k in range(10):
                fmu.doStep(currentCommunicationPoint=0.1 * k, communicationStepSize=0.1)
            fmu.terminate()
            fmu.freeInstance()
            if i in MARKS or i == cycles:
                marks[i] = rss_mb()
    finally:
        shutil.rmtree(unzipped, ignore_errors=True)
    return {"fmu": name, "cycles": cycles, "rss_mb": marks, "growth_mb": marks[cycles] - marks[MARKS[0]]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=200, help="initialisations per FMU (default 200)")
    ap.add_argument("--only", nargs="+", default=list(FMUS), help="FMUs (model identifiers)")
    ap.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(_worker(args.worker[0], int(args.worker[1]))))
        return 0
    if args.cycles <= MARKS[0]:
        ap.error(f"--cycles must exceed {MARKS[0]}")
    runs = []
    for name in args.only:
        proc = subprocess.run([sys.executable, __file__, "--worker", name, str(args.cycles)], capture_output=True,
                              text=True, cwd=ROOT, timeout=3600)
        if proc.returncode != 0:
            raise RuntimeError(f"{name}: worker failed:\n{proc.stderr[-2000:]}")
        run = json.loads(proc.stdout.strip().splitlines()[-1])
        runs.append(run)
        print(f"{name}: {args.cycles} initialisations on NEDC, growth from cycle {MARKS[0]} to {args.cycles}: "
              f"{run['growth_mb']:.2f} MB "
              f"({', '.join(f'{k}: {v:.1f}' for k, v in run['rss_mb'].items())} MB)", flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "memory.json").write_text(json.dumps({"runs": runs}, indent=1) + "\n")
    print(f"wrote {RESULTS / 'memory.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
