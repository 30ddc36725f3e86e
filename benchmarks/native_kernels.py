"""The C loops of torchspline._native against the eager code they replace, in one process.

Work: a batch of 8 SE(3) splines of 200 knots (cubic, 0.05 s, a random walk) and queries at random
times: (a) ``SE3Spline.local_jacobians`` with two derivatives (an IMU term's linearisation) and with
none (a pose term's), (b) ``SE3Spline.evaluate`` with two derivatives and with none (cost
evaluations, the clock-offset search). Each is timed with ``TORCHSPLINE_NATIVE`` set to 1 and to 0 in
alternation, medians of 15 after a warm-up; the relative vectors' linearisation is computed once
outside the timing, as the solvers share it between terms. The two paths' largest difference is printed.

Run: ``python benchmarks/native_kernels.py``.
"""

from __future__ import annotations

import os
import time

import torch
from common import cpu_name

from torchspline import SE3Spline, _native
from torchspline.lie import exp_se3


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
    return max(float((a - b).abs().max()) for a, b in zip(native, eager) if a is not None and a.is_floating_point())


def main() -> None:
    print(f"{cpu_name()}, {torch.get_num_threads()} threads, torch {torch.__version__}, native loop built: {_native.available()}")
    gen = torch.Generator().manual_seed(0)
    steps = 0.1 * torch.randn(8, 200, 6, generator=gen, dtype=torch.float64).cumsum(-2)
    spline = SE3Spline.from_poses(exp_se3(steps), dt=0.05)
    start, end = spline.time_range
    print("| call | queries | eager (ms) | native (ms) | speed-up | max difference |")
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


if __name__ == "__main__":
    main()
