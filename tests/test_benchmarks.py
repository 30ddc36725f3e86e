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


@pytest.fixture
def batched_fit(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import batched_fit

    yield batched_fit
    sys.modules.pop("batched_fit", None)
    sys.modules.pop("common", None)


def test_the_batched_fit_benchmark_checks_its_answers(batched_fit, capsys):
    # The table's run on two 2 s sequences (its answer check included), then the check itself on
    # answers that differ.
    from types import SimpleNamespace

    import torch

    batched_fit.main([2], duration_s=2.0)
    assert "| 2 |" in capsys.readouterr().out
    result = SimpleNamespace(T_body_imu=torch.eye(4, dtype=torch.float64), timeshift_poses_imu=0.001)
    moved = SimpleNamespace(T_body_imu=result.T_body_imu, timeshift_poses_imu=0.001 + 1e-8)
    assert batched_fit.check_same_answers([result], [result]) == 0.0
    with pytest.raises(SystemExit, match="the time shift by 1.0e-08 s"):
        batched_fit.check_same_answers([result], [moved])


@pytest.mark.slow
def test_the_gpu_check_dry_run_passes_and_records_each_part(monkeypatch, tmp_path):
    # The device check runs once, when a GPU is lent: its CPU dry run must pass here. A part that fails
    # is recorded with its traceback and the others still run.
    import json

    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import gpu_check

    try:
        monkeypatch.setattr(sys, "argv", ["gpu_check.py", "--device", "cpu", "--quick", "--parts", "spline,fits", "--out", str(tmp_path)])
        assert gpu_check.main() == 0
        report = json.loads((tmp_path / "gpu_check.json").read_text())
        assert set(report["parts"]) == {"spline", "fits"} and all(part["ok"] for part in report["parts"].values())
        monkeypatch.setattr(gpu_check, "implicit_gradient", lambda device: 1 / 0)
        monkeypatch.setattr(
            sys, "argv", ["gpu_check.py", "--device", "cpu", "--quick", "--parts", "gradient,spline", "--out", str(tmp_path)]
        )
        assert gpu_check.main() == 1
        report = json.loads((tmp_path / "gpu_check.json").read_text())
        assert "ZeroDivisionError" in report["parts"]["gradient"]["error"] and report["parts"]["spline"]["ok"]
    finally:
        for name in ("gpu_check", "common", "implicit_gradient", "linearisation"):
            sys.modules.pop(name, None)
