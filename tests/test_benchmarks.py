"""The benchmarks' own answer checks, on small problems: a benchmark whose check stops holding (as
``benchmarks/linearisation.py`` (f)'s did after the robust kernel's Triggs correction) fails here
rather than the next time someone runs it."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def linearisation(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the scripts import their `common` helper
    import linearisation

    yield linearisation
    sys.modules.pop("linearisation", None)
    sys.modules.pop("common", None)


@pytest.mark.parametrize("rolling", [False, True], ids=["global", "rolling"])
def test_the_target_term_check_of_linearisation_holds(linearisation, rolling):
    objective, spline, data = linearisation.target_problem(rolling, frames=20, corners=30)
    assert linearisation.target_difference(objective, spline, data) <= 1e-12
