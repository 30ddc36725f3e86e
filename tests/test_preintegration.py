"""IMU preintegration of the initialisation's windows (torchspline/_preintegration.py)."""

from __future__ import annotations

import pytest
import torch

from torchspline._preintegration import (
    _at_times,
    _gyroscope_bias_jacobians,
    _hermite,
    _integrals,
    _prefix_products,
    _preintegrate,
    _queries,
    _rotations,
    _samples,
)
from torchspline.lie import exp_so3, log_so3

F64 = torch.float64


@pytest.mark.parametrize("count", [1, 2, 3, 8, 9, 200])
def test_prefix_products_equal_the_running_product(count):
    # The preintegration's rotations by doubling equal M_0 M_1 ... M_k taken one after another.
    matrices = exp_so3(0.3 * torch.randn(count, 3, generator=torch.Generator().manual_seed(count), dtype=F64))
    running = [matrices[0]]
    for m in matrices[1:]:
        running.append(running[-1] @ m)
    torch.testing.assert_close(_prefix_products(matrices), torch.stack(running), rtol=0, atol=1e-13)


def test_an_accelerometer_bias_moves_the_integrals_by_the_integrals_of_the_rotation():
    # The closed form's accelerometer-bias columns: Δp(f - b) = Δp(f) - (∬ R) b, at the samples and,
    # by the Hermite, at any time in between.
    gen = torch.Generator().manual_seed(3)
    t = torch.cumsum(0.004 + 0.002 * torch.rand(300, generator=gen, dtype=F64), 0)
    gyroscope, accelerometer = torch.randn(2, 300, 3, generator=gen, dtype=F64)
    bias = torch.tensor([0.3, -0.2, 0.5], dtype=F64)
    samples = _samples(t)
    rotation, position, velocity = _preintegrate(samples, gyroscope, accelerometer)
    _, position_b, velocity_b = _preintegrate(samples, gyroscope, accelerometer - bias)
    integral, slope = _integrals(samples, _rotations(samples, gyroscope).flatten(-2))
    torch.testing.assert_close(position - position_b, integral.unflatten(-1, (3, 3)) @ bias, rtol=0, atol=1e-12)
    torch.testing.assert_close(velocity - velocity_b, slope.unflatten(-1, (3, 3)) @ bias, rtol=0, atol=1e-12)
    queries = _queries(t, t[0] + (t[-1] - t[0]) * torch.rand(50, generator=gen, dtype=F64))
    moved = _hermite(queries, position, velocity) - _hermite(queries, position_b, velocity_b)
    torch.testing.assert_close(moved, _hermite(queries, integral, slope).unflatten(-1, (3, 3)) @ bias, rtol=0, atol=1e-12)


@pytest.mark.parametrize("rate", [1.0, 1e-9])
def test_the_gyroscope_bias_jacobians_equal_central_differences_of_the_scheme(rate):
    # R_0(t) and Δp(t) at query times (among them sample times, where the query's step is zero, and a
    # rig at rest, rate 1e-9) moved by a bias step against the closed form's derivatives.
    gen = torch.Generator().manual_seed(5)
    t = torch.cumsum(0.004 + 0.002 * torch.rand(300, generator=gen, dtype=F64), 0)
    gyroscope, accelerometer = rate * torch.randn(300, 3, generator=gen, dtype=F64), torch.randn(300, 3, generator=gen, dtype=F64)
    samples = _samples(t)
    queries = _queries(t, torch.cat([t[0] + (t[-1] - t[0]) * torch.rand(50, generator=gen, dtype=F64), t[[0, 7, -1]]]))
    bias = rate * torch.tensor([0.3, -0.2, 0.5], dtype=F64)

    def at(b):
        rotation, position, velocity = _preintegrate(samples, gyroscope - b, accelerometer)
        return _at_times(queries, gyroscope - b, rotation, position, velocity)

    rotation_0, position_0 = at(bias)
    rotation = _rotations(samples, gyroscope - bias)
    right, d_position = _gyroscope_bias_jacobians(samples, queries, gyroscope - bias, accelerometer, rotation)
    step = 1e-5
    for i in range(3):
        shift = torch.zeros(3, dtype=F64)
        shift[i] = step
        (rotation_p, position_p), (rotation_m, position_m) = at(bias + shift), at(bias - shift)
        turned = (log_so3(rotation_0.mT @ rotation_p) - log_so3(rotation_0.mT @ rotation_m)) / (2 * step)
        torch.testing.assert_close(right[..., i], turned, rtol=0, atol=1e-9)
        torch.testing.assert_close(d_position[..., i], (position_p - position_m) / (2 * step), rtol=0, atol=1e-9)
    assert float(right.abs().max()) > 0.5 and float(d_position.abs().max()) > 1e-3  # not vacuous
