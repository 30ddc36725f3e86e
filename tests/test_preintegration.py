"""IMU preintegration of the initialisation's windows (torchspline/_preintegration.py)."""

from __future__ import annotations

import shutil

import pytest
import torch
from helpers import CountingLibrary

from torchspline import _native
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
from torchspline.lie import exp_and_right_jacobian_so3, exp_so3, log_so3

F64 = torch.float64
needs_compiler = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")


@pytest.mark.parametrize("native", ["1", "0"])
@pytest.mark.parametrize("count", [1, 2, 3, 8, 9, 200])
def test_prefix_products_equal_the_running_product(count, native, monkeypatch):
    # The preintegration's rotations (by doubling in torch, one after another in C) equal M_0 M_1 ... M_k.
    monkeypatch.setenv("TORCHSPLINE_NATIVE", native)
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


@needs_compiler
def test_the_native_lookups_and_products_equal_the_torch_code(monkeypatch):
    # The window's preintegration, query rotations and positions and gyroscope-bias derivatives by the
    # C loops (_native_window.c) and by torch, among them queries at the first and last samples (the
    # Hermite's last interval) and a lookup of 9 columns; and the C loops were the ones that ran.
    gen = torch.Generator().manual_seed(8)
    t = torch.cumsum(0.004 + 0.002 * torch.rand(300, generator=gen, dtype=F64), 0)
    gyroscope, accelerometer = torch.randn(2, 300, 3, generator=gen, dtype=F64)
    queries = _queries(t, torch.cat([t[0] + (t[-1] - t[0]) * torch.rand(80, generator=gen, dtype=F64), t[[0, 7, -2, -1]]]))

    def everything():
        samples = _samples(t)
        rotation, position, velocity = _preintegrate(samples, gyroscope, accelerometer)
        at = _at_times(queries, gyroscope, rotation, position, velocity)
        return (rotation, position, velocity, *at, *_gyroscope_bias_jacobians(samples, queries, gyroscope, accelerometer, rotation))

    library = CountingLibrary(_native._library)
    monkeypatch.setattr(_native, "_library", library)
    with torch.no_grad():
        native = everything()
    assert {"torchspline_lagrange4", "torchspline_prefix_products3", "torchspline_hermite", "torchspline_so3_exp"} <= set(library.calls)
    monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
    calls = len(library.calls)
    with torch.no_grad():
        eager = everything()
    assert len(library.calls) == calls
    for a, b in zip(native, eager):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


@needs_compiler
def test_the_native_lookups_refuse_indices_out_of_range():
    values = torch.randn(10, 3, dtype=F64)
    stencil = torch.tensor([[0, 1, 2, 10]])
    with pytest.raises(ValueError, match=r"stencil entries in \[0, 10\)"):
        _native.lagrange4(stencil, torch.full((1, 4), 0.25, dtype=F64), values)
    with pytest.raises(ValueError, match="int64 stencil"):
        _native.lagrange4(stencil.int(), torch.full((1, 4), 0.25, dtype=F64), values)
    basis, h = torch.full((4, 1, 1), 0.5, dtype=F64), torch.ones(1, 1, dtype=F64)
    with pytest.raises(ValueError, match=r"intervals in \[0, 8\]"):
        _native.hermite(torch.tensor([9]), basis, h, values, values)
    assert _native.hermite(torch.tensor([8]), basis, h, values, values).shape == (1, 3)
    # Where the C loops do not apply (a graph to keep, float32), None: the torch code runs.
    assert _native.prefix_products3(exp_so3(torch.zeros(4, 3, dtype=F64, requires_grad=True))) is None
    assert _native.lagrange4(torch.zeros(1, 4, dtype=torch.int64), torch.zeros(1, 4), values.float()) is None


@needs_compiler
def test_the_native_exponential_and_right_jacobian_equal_lie():
    # Over angles from 1e-9 rad through both sides of the series threshold (theta^2 = 1e-5) to near pi.
    axes = torch.nn.functional.normalize(torch.randn(10, 3, generator=torch.Generator().manual_seed(9), dtype=F64), dim=-1)
    angles = torch.tensor([0.0, 1e-9, 1e-4, 3.16e-3, 3.17e-3, 0.01, 0.5, 1.5, 3.0, 3.14], dtype=F64)
    omega = (angles[:, None] * axes).reshape(2, 5, 3)
    rotation, right = _native.so3_exp(omega, jacobian=True)
    expected = exp_and_right_jacobian_so3(omega)
    torch.testing.assert_close(rotation, expected[0], rtol=0, atol=1e-15)
    torch.testing.assert_close(right, expected[1], rtol=0, atol=1e-15)
    alone, none = _native.so3_exp(omega, jacobian=False)
    assert none is None and torch.equal(alone, rotation)
