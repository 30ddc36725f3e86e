"""Train a small network that corrects IMU readings, end-to-end through the spline fit, against ground truth.

The simulated IMU (``occluded_mocap.py``: 10 Hz motion capture that loses the body for 1.5 s twice per
sequence) has sensor errors the fit does not model: an accelerometer with 3% scale-factor errors and
misaligned axes, and a gyroscope that reads part of the specific force (g-sensitivity). Through the
gaps the trajectory rests on the IMU, so these errors show up as position error.

A network (a linear map plus a 6 → 32 → 32 → 6 tanh MLP; both output layers start at zero, so it
starts as the identity) maps every raw reading (gyroscope, accelerometer) to a correction added to it.
The corrected readings enter the batched Levenberg-Marquardt fit of eight sequences; the loss is the
mean squared gap error of six of them against their ground truth, differentiated through the fit by
the implicit function theorem (``levenberg_marquardt(..., differentiable=True)``) down to the
network's weights, and L-BFGS trains it. The other two sequences never enter the loss; their gap
error is the held-out error. The fit's accelerometer bias is constant here (the simulation's is), so
the network cannot hide in a drifting bias. (With the readings undistorted exactly, the gap errors are
2-4 mm; Adam, tried first, improved the training sequences and made the held-out ones worse.)

Prints ``held-out error: A -> B`` (RMS position error in the held-out sequences' gaps, mm, with the
network at its start and after training) and how much of the sensor error the network undid.
Run: ``python examples/learned_imu_correction.py``.
"""

from __future__ import annotations

import argparse
import time

import torch
from occluded_mocap import gap_error_m, gap_positions, initial_objective, simulate, terms
from torch import nn

from torchspline.solvers import levenberg_marquardt

F64 = torch.float64
TRAIN, HELD_OUT = [0, 1, 2, 3, 4, 5], [6, 7]
GRAVITY = 9.80665

# The sensor errors (unknown to the fit): accelerometer (I + S) with 3% scale and 1-2% cross-axis
# terms, gyroscope g-sensitivity G in rad/s per m/s^2.
SCALE = torch.tensor([[0.03, 0.015, -0.01], [0.0, -0.03, 0.02], [0.0, 0.0, 0.025]], dtype=F64)
G_SENSITIVITY = torch.tensor([[0.0, 0.002, 0.0], [-0.002, 0.0, 0.001], [0.001, 0.0, 0.0]], dtype=F64)


def distort(gyroscope: torch.Tensor, accelerometer: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Readings ``(M, 3)`` with the sensor errors above."""
    return gyroscope + accelerometer @ G_SENSITIVITY.T, accelerometer + accelerometer @ SCALE.T


class ImuCorrection(nn.Module):
    """Per reading, a correction to gyroscope (rad/s) and accelerometer (m/s²): ``(..., M, 3)`` twice in and out."""

    def __init__(self, hidden: int = 32) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(6, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 6))
        self.linear = nn.Linear(6, 6)
        for layer in (self.net[-1], self.linear):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)
        self.double()

    def forward(self, gyroscope: torch.Tensor, accelerometer: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        inputs = torch.cat([gyroscope, accelerometer / GRAVITY], -1)
        correction = self.linear(inputs) + self.net(inputs)
        return gyroscope + 0.1 * correction[..., :3], accelerometer + correction[..., 3:]


def solve(objective, data, network, differentiable: bool):
    gyroscope, accelerometer = network(data.gyroscope, data.accelerometer)
    if not differentiable:
        gyroscope, accelerometer = gyroscope.detach(), accelerometer.detach()
    scale = torch.zeros(3, dtype=F64)
    result = levenberg_marquardt(
        objective,
        objective.trajectory,
        terms(data, scale, gyroscope, accelerometer),
        max_iterations=10,
        tolerance=1e-10,
        differentiable=differentiable,
    )
    return gap_error_m(gap_positions(objective, result.parameters, data), data), result


def residual_sensor_error(network: ImuCorrection, data) -> float:
    """RMS over the readings of (corrected - undistorted) accelerometer, as a fraction of the distortion's."""
    with torch.no_grad():
        accelerometer = data.accelerometer.reshape(-1, 3)
        undistorted = torch.linalg.solve(torch.eye(3, dtype=F64) + SCALE, accelerometer.T).T
        gyroscope = data.gyroscope.reshape(-1, 3)
        _, corrected = network(gyroscope, accelerometer)
        return float((corrected - undistorted).norm() / (accelerometer - undistorted).norm())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=15, help="L-BFGS iterations (default 15)")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    torch.manual_seed(0)

    data = simulate(TRAIN + HELD_OUT, distort=distort, drift=False)
    objective = initial_objective(data, drifting_bias=False)
    network = ImuCorrection()
    with torch.no_grad():
        errors, _ = solve(objective, data, network, differentiable=False)
    before = float(errors[HELD_OUT].square().mean().sqrt()) * 1e3
    print(f"before training: gap errors (mm) {[round(1e3 * e, 2) for e in errors.tolist()]}")

    # L-BFGS with a line search: every evaluation is a warm-started fit and one implicit backward pass.
    optimiser = torch.optim.LBFGS(network.parameters(), lr=1.0, max_iter=args.steps, history_size=10, line_search_fn="strong_wolfe")
    evaluations = []

    def closure():
        optimiser.zero_grad()
        errors, result = solve(objective, data, network, differentiable=True)
        loss = (1e3 * errors[TRAIN]).square().mean()
        loss.backward()
        evaluations.append(float(loss.detach()))
        print(f"evaluation {len(evaluations):2d}: training loss {evaluations[-1]:9.3f} mm^2 ({result.iterations} solver iterations)")
        return loss

    optimiser.step(closure)
    with torch.no_grad():
        errors, result = solve(objective, data, network, differentiable=False)
    after = float(errors[HELD_OUT].square().mean().sqrt()) * 1e3
    print(f"after training: gap errors (mm) {[round(1e3 * e, 2) for e in errors.tolist()]}; converged: {result.converged}")
    print(f"accelerometer error left after the correction: {100 * residual_sensor_error(network, data):.0f}% of the distortion")
    print(f"held-out error: {before:.3f} -> {after:.3f}")
    print(f"(RMS position error in the held-out sequences' gaps, mm; {time.perf_counter() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
