"""Robustness on any cycle: every property of invdyn.properties.check_run, for SP and FP, in
process (the inverse, then the open-loop replay of its step means into the forward model).

* every cycle of the corpus (``cycles/corpus/``, public cycles the built-ins do not cover) and
  every built-in cycle;
* the regression cycles (``tests/regression_cycles/``): generated cycles on which a property
  once failed, each with the failure it found in its header;
* generated cycles: seeded micro-trips from the Markov generator (``invdyn.cyclegen``) over all
  profiles, and hypothesis-drawn lists of manoeuvres (``_cycle_strategies``: crawls and
  re-accelerations, short stops, hard launches), so that a failure shrinks to a short cycle.
  ``derandomize``: the same examples on every machine, so no verdict hangs on a random seed.

The bounds are the checker's own (round trip 0.5 km/h, departures outside saturations and
rejoins 0.2 km/h, inside a rejoin 2 km/h, no gear A -> B -> A within 2 s); a failure message
names the cycle, so it can be rerun with ``invdyn check``.
"""
from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings

from _cycle_strategies import cycles
from invdyn import fp, sp
from invdyn.cyclegen import PROFILES, generate_cycle
from invdyn.cycles import builtin_names, load_cycle, read_cycle_csv
from invdyn.inverse import simulate_inverse
from invdyn.properties import check_run

ROOT = Path(__file__).resolve().parents[1]
CORPUS = sorted((ROOT / "cycles" / "corpus").glob("*.csv"))
REGRESSIONS = sorted((Path(__file__).parent / "regression_cycles").glob("*.csv"))
MODELS = {"SP": sp.SPParams(), "FP": fp.FPParams()}
#: generated cycles per power train: Markov seeds plus hypothesis examples (300 in all)
MARKOV_SEEDS = 200
HYPOTHESIS_EXAMPLES = 100
#: length of a Markov cycle [s]: a few micro-trips of every profile, and short enough that 300
#: cycles per power train stay within minutes
MARKOV_DURATION = 60.0


def _verdict(cycle, model):
    P = MODELS[model]
    return check_run(simulate_inverse(cycle, P), cycle, P)


def test_the_corpus_is_there():
    assert len(CORPUS) >= 20 and len(REGRESSIONS) >= 10


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("path", [*builtin_names(), *CORPUS, *REGRESSIONS],
                         ids=lambda p: p if isinstance(p, str) else p.stem)
def test_every_corpus_and_regression_cycle_is_trustworthy(path, model):
    cycle = load_cycle(path) if isinstance(path, str) else read_cycle_csv(path)
    check = _verdict(cycle, model)
    assert check.ok, check.summary()


@pytest.mark.parametrize("model", MODELS)
def test_generated_markov_cycles_are_trustworthy(model):
    failed = []
    for seed in range(MARKOV_SEEDS):
        cycle = generate_cycle(seed, MARKOV_DURATION, profile=PROFILES[seed % len(PROFILES)])
        check = _verdict(cycle, model)
        if not check.ok:
            failed.append(check.summary())
    assert not failed, f"{len(failed)} of {MARKOV_SEEDS} generated cycles fail:\n" + "\n".join(failed)


@pytest.mark.parametrize("model", MODELS)
def test_hypothesis_cycles_are_trustworthy(model):
    @settings(max_examples=HYPOTHESIS_EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(cycles(max_size=3))
    def trustworthy(cycle):
        check = _verdict(cycle, model)
        assert check.ok, check.summary()

    trustworthy()
