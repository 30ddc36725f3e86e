"""The truth-free initialisation's windows: the preintegration's C loops against the torch code.

Work: (a) the pieces a window's Gauss-Newton step repeats, for 400 samples (2 s at 200 Hz) and
3,000 rays: the four-point lookup of 3 columns at the samples' Gauss points and at the rays' midpoints,
the rotations' prefix products, the cubic Hermite of 9 columns at the rays, and the SO(3) exponentials
with their right Jacobians at the rays (with ``TORCHSPLINE_NATIVE`` 1 and 0 in alternation: the C
loops of ``_native_window.c`` against ``_preintegration``'s torch code; medians of 200 calls after a
warm-up); then (b) ``initialise_recording`` on a simulated 20 s recording
(``sim_tracks.tracks_scenario``, 13 windows), two rounds alternating, with the largest difference of
the starting trajectories' control poses.

Run: ``python benchmarks/window_init.py``.
"""

from __future__ import annotations

import os
import time

import torch
from common import cpu_name, median_of

from torchspline import _preintegration as pre
from torchspline.fusion.recording import initialise_recording
from torchspline.sim_tracks import tracks_scenario

F64 = torch.float64


def switched(native: bool, fn):
    os.environ["TORCHSPLINE_NATIVE"] = "1" if native else "0"
    try:
        return fn()
    finally:
        os.environ.pop("TORCHSPLINE_NATIVE", None)


def main() -> None:
    print(f"{cpu_name()}, {torch.get_num_threads()} threads, torch {torch.__version__}")
    gen = torch.Generator().manual_seed(0)
    t = torch.cumsum(torch.full((400,), 0.005, dtype=F64), 0)
    gyroscope = torch.randn(400, 3, generator=gen, dtype=F64)
    samples = pre._samples(t)
    queries = pre._queries(t, t[0] + (t[-1] - t[0]) * torch.rand(3000, generator=gen, dtype=F64))
    rotation = pre._rotations(samples, gyroscope)
    steps = pre.exp_so3(0.005 * gyroscope[1:])
    nine = torch.randn(400, 9, generator=gen, dtype=F64)
    phi = queries.midpoint(gyroscope) * queries.s
    pieces = {
        "lookup at the Gauss points, 3 columns": lambda: samples.lookup(gyroscope),
        "lookup at the rays' midpoints, 3 columns": lambda: queries.midpoint(gyroscope),
        "prefix products of 399 rotations": lambda: pre._prefix_products(steps),
        "Hermite at the rays, 9 columns": lambda: pre._hermite(queries, nine, nine),
        "exp and right Jacobian at the rays": lambda: pre._exp_and_right_jacobian(phi),
        "the rays' rotations (lookup, exp, product)": lambda: pre._rotations_at(queries, gyroscope, rotation),
    }
    print("\n| piece | torch (us) | C (us) | speed-up |\n|---|---:|---:|---:|")
    with torch.no_grad():
        for name, fn in pieces.items():
            eager, native = (1e6 * switched(flag, lambda: median_of(fn)) for flag in (False, True))
            print(f"| {name} | {eager:.0f} | {native:.0f} | {eager / native:.1f}x |")

    scenario = tracks_scenario(duration_s=20.0, seed=0)
    imu, tracks, rig = scenario.imu_data, scenario.observations, scenario.rig

    def initialise():
        start = time.perf_counter()
        found = initialise_recording(imu, tracks, rig)
        return time.perf_counter() - start, found.trajectory.reference_poses

    switched(True, initialise)  # warm-up: the C library's build, first calls
    rows = {False: [], True: []}
    poses = {}
    for _ in range(2):
        for native in (False, True):
            seconds, poses[native] = switched(native, initialise)
            rows[native].append(seconds)
    difference = float((poses[True] - poses[False]).abs().max())
    print("\n| initialise_recording, simulated 20 s | torch (s) | C (s) | max |ΔT| of the control poses |\n|---|---:|---:|---:|")
    print(f"| two rounds | {', '.join(f'{s:.2f}' for s in rows[False])} | {', '.join(f'{s:.2f}' for s in rows[True])} | {difference:.1e} |")


if __name__ == "__main__":
    main()
