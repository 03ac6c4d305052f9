"""A bounded run of tools/fuzz.py: a few hundred mutated inputs per parser, and nothing but
that parser's own LensdError subclass may come out (the full 10^5-per-parser run is the
tool's, see its docstring)."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "fuzz.py"


@pytest.fixture(scope="module")
def fuzz():
    spec = importlib.util.spec_from_file_location("lensd_fuzz_tool", TOOL)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


CASES = {"map": 300, "pth": 200, "events": 250, "config": 300, "bus": 400}


@pytest.mark.parametrize("target", sorted(CASES))
def test_fuzzed_inputs_raise_only_the_parsers_own_error(fuzz, target, tmp_path):
    rep = fuzz.fuzz(target, CASES[target], seed=1, out=tmp_path / "findings", slow_s=30.0, timeout_s=60,
                    work=tmp_path, quiet=True)
    assert rep.cases == CASES[target]
    assert rep.counts["bug"] == 0, "\n\n".join(rep.bugs[:3])
    # the mutator reaches both sides: some inputs still parse, most are refused
    assert rep.counts["refused"] > 0 and rep.counts["accepted"] > 0, dict(rep.counts)


def test_the_fuzzer_reports_a_crash_as_a_bug_and_saves_the_input(fuzz, tmp_path, monkeypatch):
    target = fuzz.TARGETS["bus"]
    monkeypatch.setattr(target, "run", lambda self, case: {}["no such key"])
    rep = fuzz.fuzz("bus", 5, seed=0, out=tmp_path / "out", work=tmp_path, quiet=True)
    assert rep.counts["bug"] == 5 and "KeyError" in rep.bugs[0]
    assert len(list((tmp_path / "out").glob("bus-*.input"))) == 5
