"""The C loops of torchspline._native against the eager code they replace, in one process.

Work: a batch of 8 SE(3) splines of 200 knots (cubic, 0.05 s, a random walk) and queries at random
times: (a) ``SE3Spline.local_jacobians`` with two derivatives (an IMU term's linearisation) and with
none (a pose term's), (b) ``SE3Spline.evaluate`` with two derivatives and with none (cost
evaluations, the clock-offset search), both from the control poses on, and the control poses and
their relative vectors alone (``_control_parts``, ``relative_tangents``). Then the solvers' loops: (c) ``bordered_solve_ex`` of the
Gauss-Newton system of 8 x 203 and 1 x 2900 knots with 15 global columns (an LM step of the mocap
fit: 10 s sequences, and EuRoC V1_01_easy's 145 s), (d) the Gauss-Newton sums of 8 x 1024 IMU-like
rows (d = 6, 24 spline columns, 15 globals: one chunk of a batched mocap linearisation) into the
band, SegmentBins and einsums against ``_native.normal_equations``, (e) the IMU term's closed-form
linearisation (``ImuModel.linearised_residuals`` with row weights, extrinsic, time shift, gravity and
biases estimated) of 8 x 1024 samples, the spline's evaluation included (native or eager with the
rest), (f) a solver linearisation's C path for an IMU-like term, the spline's closed form with two
derivatives and the chained sums (d = 6 rows in 12 of the 18 outputs, 15 globals), with the local
Jacobians stored by the spline loop and read back by the sums against deferred to the sums, which
compute each row's (both native: this row compares the two, not C against torch). Each is timed
with ``TORCHSPLINE_NATIVE`` set to 1 and to 0 in alternation, medians of 15 after a warm-up; the
relative vectors' linearisation is computed once outside the timing, as the solvers share it between
terms. The two paths' largest difference is printed, relative to the largest magnitude of each
output.

Run: ``python benchmarks/native_kernels.py``.
"""

from __future__ import annotations

import os
import time

import torch
from common import cpu_name

from torchspline import SE3Spline, _native
from torchspline.imu import ConstantBias, Gravity, ImuModel, ImuNoise
from torchspline.lie import exp_se3
from torchspline.solvers import BlockBandedMatrix, bordered_solve_ex
from torchspline.solvers.banded import SegmentBins, across_sequences


def _median_ms(fn, repeats: int = 15) -> dict[str, float]:
    times: dict[str, list[float]] = {"1": [], "0": []}
    for flag in times:
        os.environ["TORCHSPLINE_NATIVE"] = flag
        fn()
    for _ in range(repeats):
        for flag, record in times.items():
            os.environ["TORCHSPLINE_NATIVE"] = flag
            start = time.perf_counter()
            fn()
            record.append(time.perf_counter() - start)
    os.environ.pop("TORCHSPLINE_NATIVE")
    return {flag: 1e3 * sorted(record)[repeats // 2] for flag, record in times.items()}


def _difference(fn) -> float:
    os.environ["TORCHSPLINE_NATIVE"] = "1"
    native = fn()
    os.environ["TORCHSPLINE_NATIVE"] = "0"
    eager = fn()
    os.environ.pop("TORCHSPLINE_NATIVE")
    pairs = [(a, b) for a, b in zip(native, eager) if a is not None and a.is_floating_point()]
    return max(float((a - b).abs().max() / b.abs().max().clamp_min(1e-300)) for a, b in pairs)


def main() -> None:
    print(f"{cpu_name()}, {torch.get_num_threads()} threads, torch {torch.__version__}, native loop built: {_native.available()}")
    gen = torch.Generator().manual_seed(0)
    steps = 0.1 * torch.randn(8, 200, 6, generator=gen, dtype=torch.float64).cumsum(-2)
    spline = SE3Spline.from_poses(exp_se3(steps), dt=0.05)
    start, end = spline.time_range
    print("| call | queries | eager (ms) | native (ms) | speed-up | max relative difference |")
    print("|---|---:|---:|---:|---:|---:|")
    with torch.no_grad():
        linearisation = spline.relative_linearisation()
        for per_sequence in (256, 2000):
            t = start + (end - start) * torch.rand(8, per_sequence, generator=gen, dtype=torch.float64)
            calls = {
                "local_jacobians, 2 derivatives": lambda: spline.local_jacobians(t, 2, linearisation),
                "local_jacobians, 0 derivatives": lambda: spline.local_jacobians(t, 0, linearisation),
                "evaluate, 2 derivatives": lambda: spline.evaluate(t, 2),
                "evaluate, 0 derivatives": lambda: spline.evaluate(t, 0),
            }
            for name, fn in calls.items():
                ms = _median_ms(fn)
                print(f"| {name} | 8 x {per_sequence} | {ms['0']:.1f} | {ms['1']:.1f} | {ms['0'] / ms['1']:.1f}x | {_difference(fn):.1e} |")

        def control():
            rotation, position = spline._control_parts()
            return rotation, position, spline.relative_tangents(rotation, position)

        _row("control poses and relative vectors", "8 x 200 knots", control)
    solvers(gen)


def _system(gen: torch.Generator, batch: int, knots: int, globals_: int = 15):
    """A random positive-definite bordered system of spline shape: ``(band, border, corner, g_b, g_g)``."""
    band = BlockBandedMatrix.zeros((batch,), knots, 4, 6, dtype=torch.float64)
    rows = torch.randn(batch, 2 * knots, 12, 24, generator=gen, dtype=torch.float64)
    band.add_local(torch.randint(0, knots - 3, (batch, 2 * knots), generator=gen), rows.mT @ rows)
    band.add_diagonal(1.0)
    border = 0.1 * torch.randn(batch, knots, 6, globals_, generator=gen, dtype=torch.float64)
    corner = (100.0 * knots) * torch.eye(globals_, dtype=torch.float64).expand(batch, globals_, globals_)
    rhs_band = torch.randn(batch, knots, 6, generator=gen, dtype=torch.float64)
    return band, border, corner, rhs_band, torch.randn(batch, globals_, generator=gen, dtype=torch.float64)


def solvers(gen: torch.Generator) -> None:
    print("\n| solver call | size | torch (ms) | native (ms) | speed-up | max relative difference |")
    print("|---|---:|---:|---:|---:|---:|")
    for batch, knots in ((8, 203), (1, 2900)):
        system = _system(gen, batch, knots)

        def solve(system=system):
            return bordered_solve_ex(*system)[:2]

        _row("bordered_solve_ex, 16 columns", f"{batch} x {knots} knots", solve)
    batch, rows, knots = 8, 1024, 203
    segment = torch.randint(0, knots - 3, (batch, rows), generator=gen).sort(-1).values
    jacobian = torch.randn(batch, rows, 6, 24, generator=gen, dtype=torch.float64)
    residual = torch.randn(batch, rows, 6, generator=gen, dtype=torch.float64)
    global_jacobian = torch.randn(batch, rows, 6, 15, generator=gen, dtype=torch.float64)

    def sums():
        band = BlockBandedMatrix.zeros((batch,), knots, 4, 6, dtype=torch.float64)
        gradient, border = torch.zeros(batch, 6 * knots, dtype=torch.float64), torch.zeros(batch, 6 * knots, 15, dtype=torch.float64)
        corner, global_gradient = torch.zeros(batch, 15, 15, dtype=torch.float64), torch.zeros(batch, 15, dtype=torch.float64)
        outputs = (band.band, gradient, border, corner, global_gradient)
        if os.environ.get("TORCHSPLINE_NATIVE") == "0":  # what _linearise did before: bins and einsums
            bins = SegmentBins(across_sequences(segment, (batch,), knots), batch * knots)
            flat = (jacobian.reshape(-1, 6, 24), residual.reshape(-1, 6), border.view(-1, 15), global_jacobian.reshape(-1, 6, 15))
            bins.accumulate(band, gradient.view(-1), flat[0], flat[1], flat[2], flat[3])
            corner += torch.einsum("bmdg,bmdh->bgh", global_jacobian, global_jacobian)
            global_gradient += torch.einsum("bmdg,bmd->bg", global_jacobian, residual)
        else:
            _native.normal_equations(segment, jacobian, residual, global_jacobian, *outputs)
        return outputs

    _row("Gauss-Newton sums, d = 6, 24 + 15 columns", f"{batch} x {rows} rows", sums)
    imu_term(gen)
    deferred(gen)


def imu_term(gen: torch.Generator) -> None:
    batch, samples = 8, 1024
    steps = 0.1 * torch.randn(batch, 60, 6, generator=gen, dtype=torch.float64).cumsum(-2)
    spline = SE3Spline.from_poses(exp_se3(steps), dt=0.05)
    start, end = spline.time_range
    extrinsic = exp_se3(torch.tensor([0.05, -0.03, 0.02, 0.3, 0.2, -0.1], dtype=torch.float64)).expand(batch, 4, 4)
    model = ImuModel(
        ImuNoise(2.0e-3, 3.0e-3, 1.7e-4, 2.0e-5, 200.0),
        gravity=Gravity(torch.tensor([0.5, -0.3, -9.78], dtype=torch.float64).expand(batch, 3)),
        gyroscope_bias=ConstantBias(torch.zeros(batch, 3, dtype=torch.float64)),
        accelerometer_bias=ConstantBias(torch.zeros(batch, 3, dtype=torch.float64)),
        T_body_imu=extrinsic,
        timeshift_spline_imu=torch.full((batch,), 0.004, dtype=torch.float64),
        estimate_extrinsic=True,
        estimate_timeshift=True,
    )
    t = torch.linspace(start + 0.05, end - 0.05, samples, dtype=torch.float64).expand(batch, samples)
    gyroscope = torch.randn(batch, samples, 3, generator=gen, dtype=torch.float64)
    accelerometer = 9.0 * torch.randn(batch, samples, 3, generator=gen, dtype=torch.float64)
    weight = torch.rand(batch, samples, 6, generator=gen, dtype=torch.float64)

    def linearised():
        found = model.linearised_residuals(spline, t, gyroscope, accelerometer, weight)
        return (found.residual, found.d_outputs, *(j for _, j in found.parameters))

    with torch.no_grad():
        _row("IMU closed form with weights", f"{batch} x {samples} samples", linearised)


def deferred(gen: torch.Generator) -> None:
    print("\n| closed form + chained sums | size | local Jacobians stored (ms) | deferred (ms) | speed-up | max relative difference |")
    print("|---|---:|---:|---:|---:|---:|")
    outputs = torch.tensor([0, 1, 2, 6, 7, 8, 12, 13, 14, 15, 16, 17])  # e, omega, alpha, a
    for batch, samples in ((8, 1024), (1, 2000)):
        steps = 0.1 * torch.randn(batch, 203, 6, generator=gen, dtype=torch.float64).cumsum(-2)
        spline = SE3Spline.from_poses(exp_se3(steps), dt=0.05)
        start, end = spline.time_range
        t = (start + (end - start) * torch.rand(batch, samples, generator=gen, dtype=torch.float64)).sort(-1).values
        rows = [torch.randn(batch, samples, 6, *shape, generator=gen, dtype=torch.float64) for shape in ((12,), (), (15,))]
        query = torch.arange(batch * samples).reshape(batch, samples)
        with torch.no_grad():
            linearisation = spline.relative_linearisation()
        _row(
            "closed form, 2 derivatives, + chained sums",
            f"{batch} x {samples} queries",
            _linearise(spline, t, linearisation, rows, outputs, query),
        )


def _linearise(spline, t, linearisation, rows, outputs, query):
    """One term's C path as the solvers run it; with TORCHSPLINE_NATIVE=0 the local Jacobians are
    stored (both paths native)."""
    d_outputs, residual, global_jacobian = rows
    batch, knots = t.shape[0], spline.num_knots

    def linearise():
        stored = os.environ.get("TORCHSPLINE_NATIVE") == "0"
        os.environ["TORCHSPLINE_NATIVE"] = "1"
        with torch.no_grad():
            segment, _, _, d_local, _ = spline.local_jacobians(t, 2, linearisation, defer=not stored)
        local = d_local.reshape(-1, *d_local.shape[-2:]) if stored else d_local
        sums = [BlockBandedMatrix.zeros((batch,), knots, 4, 6, dtype=torch.float64).band]
        sums += [
            torch.zeros(*shape, dtype=torch.float64) for shape in ((batch, 6 * knots), (batch, 6 * knots, 15), (batch, 15, 15), (batch, 15))
        ]
        assert _native.normal_equations(
            segment, _native.ChainedJacobian(d_outputs, local, outputs, query), residual, global_jacobian, *sums
        )
        os.environ["TORCHSPLINE_NATIVE"] = "0" if stored else "1"
        return sums

    return linearise


def _row(name: str, size: str, fn) -> None:
    ms = _median_ms(fn)
    print(f"| {name} | {size} | {ms['0']:.1f} | {ms['1']:.1f} | {ms['0'] / ms['1']:.1f}x | {_difference(fn):.1e} |")


if __name__ == "__main__":
    main()
