"""Tune noise weights by gradient descent through the spline fit, so that a held-out trajectory error drops.

Four simulated sequences (``occluded_mocap.py``): an IMU and 10 Hz motion capture that loses the body
for 1.5 s twice per sequence. The fit's hyperparameters are three log factors on the configured noise:
the gyroscope's and the accelerometer's white noise and the accelerometer bias random walk. They start
30x too pessimistic about the IMU (a common first guess from a datasheet and a vibrating mount), so
the fit leans on the smoothness of the spline through the gaps.

Each step solves all four sequences in one batched Levenberg-Marquardt, warm-started from the last
solution, and differentiates the training loss (the mean squared gap error of the first three
sequences against their ground truth) with respect to the factors by the implicit function theorem
(``levenberg_marquardt(..., differentiable=True)``); Adam takes the step. The fourth sequence never
enters the loss: its gap error is the held-out error. Before tuning, the implicit gradient is checked
against a central finite difference of re-solved fits.

Prints ``gradient check: relative error X`` and ``held-out error: A -> B`` (RMS position error in the
held-out sequence's gaps, mm, before and after tuning). Run: ``python examples/tune_hyperparameters.py``.
"""

from __future__ import annotations

import argparse
import copy
import math
import time

import torch
from occluded_mocap import gap_error_m, gap_positions, initial_objective, simulate, terms

from torchspline.solvers import levenberg_marquardt

TRAIN, HELD_OUT = [0, 1, 2], 3


def solve(objective, data, log_sigma_scale, differentiable=True):
    return levenberg_marquardt(
        objective, objective.trajectory, terms(data, log_sigma_scale), max_iterations=40, tolerance=1e-13, differentiable=differentiable
    )


def gap_errors(objective, data, log_sigma_scale, differentiable=True):
    """Per sequence, RMS gap error (m), differentiable in ``log_sigma_scale`` when asked."""
    result = solve(objective, data, log_sigma_scale, differentiable)
    parameters = result.parameters if differentiable else {}
    return gap_error_m(gap_positions(objective, parameters, data), data), result


def training_loss(errors: torch.Tensor) -> torch.Tensor:
    """Mean squared gap error of the training sequences, mm^2."""
    return (1e3 * errors[TRAIN]).square().mean()


def gradient_check(start, data, log_sigma_scale, h=1e-3) -> float:
    """Relative error of the implicit directional derivative along a fixed direction against a central
    finite difference (each side re-solved to convergence from the same start)."""
    direction = torch.tensor([0.6, 0.7, 0.4], dtype=torch.float64)
    direction = direction / direction.norm()
    phi = log_sigma_scale.detach().clone().requires_grad_(True)
    errors, _ = gap_errors(copy.deepcopy(start), data, phi)
    (gradient,) = torch.autograd.grad(training_loss(errors), phi)
    analytic = float(gradient @ direction)
    with torch.no_grad():
        plus = training_loss(gap_errors(copy.deepcopy(start), data, phi.detach() + h * direction, differentiable=False)[0])
        minus = training_loss(gap_errors(copy.deepcopy(start), data, phi.detach() - h * direction, differentiable=False)[0])
    numeric = float(plus - minus) / (2 * h)
    return abs(analytic - numeric) / max(abs(numeric), 1e-300)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10, help="gradient steps (default 10)")
    parser.add_argument("--learning-rate", type=float, default=0.4, help="Adam's step on the log factors (default 0.4)")
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    started = time.perf_counter()

    data = simulate(TRAIN + [HELD_OUT])
    log_sigma_scale = torch.full((3,), math.log(30.0), dtype=torch.float64)
    objective = initial_objective(data)
    with torch.no_grad():
        errors, result = gap_errors(objective, data, log_sigma_scale, differentiable=False)
    before = float(errors[HELD_OUT]) * 1e3
    print(f"initial fit: {result.iterations} iterations; gap errors (mm) {[round(1e3 * e, 2) for e in errors.tolist()]}")

    relative_error = gradient_check(objective, data, log_sigma_scale)
    print(f"gradient check: relative error {relative_error:.2e}")

    phi = log_sigma_scale.clone().requires_grad_(True)
    optimiser = torch.optim.Adam([phi], lr=args.learning_rate)
    for step in range(args.steps):
        optimiser.zero_grad()
        errors, result = gap_errors(objective, data, phi)  # warm start: the objective holds the last solution
        loss = training_loss(errors)
        loss.backward()
        optimiser.step()
        factors = ", ".join(f"{math.exp(v):.2f}" for v in phi.detach().tolist())
        print(f"step {step:2d}: training loss {float(loss.detach()):8.3f} mm^2, {result.iterations:2d} iterations, sigmas x ({factors})")
    with torch.no_grad():
        errors, result = gap_errors(objective, data, phi.detach(), differentiable=False)
    after = float(errors[HELD_OUT]) * 1e3
    print(f"final fit: gap errors (mm) {[round(1e3 * e, 2) for e in errors.tolist()]}; converged: {result.converged}")
    print(f"held-out error: {before:.3f} -> {after:.3f}")
    print(f"(RMS position error in the held-out sequence's gaps, mm; {time.perf_counter() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
