"""The examples run and report what they claim."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_spline_demo(tmp_path):
    plot = tmp_path / "demo.png"
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "spline_demo.py"), "--duration", "8", "--output", str(plot)],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    out = result.stdout
    assert "converged: True" in out
    errors = {name: float(value) for name, value in re.findall(r"^  (\w+)\s+([0-9.]+) ", out, flags=re.M)}
    assert set(errors) == {"position", "attitude", "angular_velocity_body", "velocity_world", "acceleration_world"}
    # The fit averages the 1 mm / 0.5 mrad sample noise down, and its derivatives follow the closed form.
    assert errors["position"] < 1.0 and errors["attitude"] < 0.5
    assert errors["angular_velocity_body"] < 0.01 and errors["velocity_world"] < 0.01
    assert errors["acceleration_world"] < 0.1
    assert plot.stat().st_size > 10_000


def run_example(name: str, *args: str) -> str:
    result = subprocess.run([sys.executable, str(ROOT / "examples" / name), *args], capture_output=True, text=True, timeout=600, check=True)
    return result.stdout


@pytest.mark.slow
def test_tune_hyperparameters_prints_its_check_and_lowers_the_held_out_error():
    # Fewer steps than the example's default (10) to keep CI short; the default run is in docs/benchmarks.md.
    out = run_example("tune_hyperparameters.py", "--steps", "2")
    check = re.findall(r"^gradient check: relative error (\S+)$", out, flags=re.M)
    held_out = re.findall(r"^held-out error: (\S+) -> (\S+)$", out, flags=re.M)
    assert len(check) == 1 and len(held_out) == 1, out
    assert float(check[0]) < 1e-3  # measured 5.9e-7
    before, after = map(float, held_out[0])
    assert after < 0.9 * before, out  # measured 8.048 -> 6.571 mm after 2 steps (6.03 after 3, 4.89 after 10)


@pytest.mark.slow
def test_learned_imu_correction_lowers_the_held_out_error():
    # 4 of the default 15 L-BFGS iterations: measured 44.96 -> 39.51 mm (the default gives 11.25; after
    # 3 iterations the held-out error was 58.6, the early iterations overshoot).
    out = run_example("learned_imu_correction.py", "--steps", "4")
    held_out = re.findall(r"^held-out error: (\S+) -> (\S+)$", out, flags=re.M)
    assert len(held_out) == 1, out
    before, after = map(float, held_out[0])
    assert after < 0.95 * before, out
