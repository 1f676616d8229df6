"""Run FMUs in libcosim (libcosimpy) in a process of its own and print every output after
each step as JSON; used by test_ssp.py, so that a libcosim failure (it aborts the process
when an FMU call fails inside its worker threads) fails a test instead of the test session.

Usage: python _libcosim_run.py SPEC_JSON
SPEC: {"ssp": path or null, "fmus": {instance name: fmu path}, "step": s, "steps": n}
Output: {instance name: [[output values in model description order] per step]}
"""
from __future__ import annotations

import json
import sys

from fmpy import read_model_description
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimObserver import CosimObserver
from libcosimpy.CosimSlave import CosimLocalSlave

NS = 1_000_000_000  # libcosim counts time in integer nanoseconds


def main(spec: dict) -> dict:
    log_output_level(CosimLogLevel.ERROR)
    step_ns = round(spec["step"] * NS)
    if spec["ssp"]:
        execution = CosimExecution.from_ssp_file(spec["ssp"], step_size=step_ns)
        index = {name: execution.slave_index_from_instance_name(name) for name in spec["fmus"]}
    else:
        execution = CosimExecution.from_step_size(step_size=step_ns)
        index = {name: execution.add_local_slave(CosimLocalSlave(fmu_path=path, instance_name=name))
                 for name, path in spec["fmus"].items()}
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer=observer)
    outputs = {name: [(v.type, v.valueReference) for v in read_model_description(path).modelVariables
                      if v.causality == "output" and v.type in ("Real", "Integer")]
               for name, path in spec["fmus"].items()}
    rows = {name: [] for name in spec["fmus"]}
    for _ in range(spec["steps"]):
        if not execution.step():
            raise RuntimeError("libcosim: step failed")
        for name, outs in outputs.items():
            real = [vr for t, vr in outs if t == "Real"]
            integer = [vr for t, vr in outs if t == "Integer"]
            r = dict(zip(real, observer.last_real_values(index[name], real))) if real else {}
            i = dict(zip(integer, observer.last_integer_values(index[name], integer))) if integer else {}
            rows[name].append([r[vr] if t == "Real" else i[vr] for t, vr in outs])
    return rows


if __name__ == "__main__":
    print(json.dumps(main(json.loads(sys.argv[1]))))
