"""Batched against sequential IMU-to-mocap fits: throughput against the number of sequences B.

Work: B simulated mocap recordings (``torchspline.sim.mocap_scenario``, 10 s each, 100 Hz poses,
200 Hz IMU, different seeds), fitted by ``calibrate_imu_to_mocap`` end to end (spline fit to the poses,
initialisation, three Levenberg-Marquardt rounds) once in one batched solve and once one sequence after
another. One timed run each (the fits take seconds); the benchmark checks that both give the same
answers.

Then sequences of different lengths (three of 10 s, one of 40 s): one padded batch, the default
batches of similar lengths (``mocap._BATCH_LENGTH_RATIO``) and one sequence after another.

Run: ``python benchmarks/batched_fit.py [B ...] [--duration S]`` (default 1 2 4 8, 10 s; with
``--duration`` the recordings last S seconds and the mixed-length case is left out).
"""

from __future__ import annotations

import sys

import torch
from common import cpu_name, timed

from torchspline import MocapSequence, calibrate_imu_to_mocap, mocap
from torchspline.sim import mocap_scenario


def main(sizes: list[int], duration_s: float | None = None) -> None:
    print(f"{cpu_name()}, {torch.get_num_threads()} threads, torch {torch.__version__}, {duration_s or 10.0:g} s sequences")
    scenarios = [mocap_scenario(duration_s=duration_s or 10.0, seed=seed) for seed in range(max(sizes))]
    noise = scenarios[0].imu.noise
    print("| B | batched (s) | sequential (s) | speed-up | batched sequences/s | max |ΔT_body_imu| |")
    print("|---:|---:|---:|---:|---:|---:|")
    for b in sizes:
        sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios[:b]]
        t_batched, batched = timed(lambda: calibrate_imu_to_mocap(sequences, noise, batched=True))
        t_sequential, sequential = timed(lambda: calibrate_imu_to_mocap(sequences, noise, batched=False))
        difference = max(float((x.T_body_imu - y.T_body_imu).abs().max()) for x, y in zip(batched, sequential))
        print(f"| {b} | {t_batched:.1f} | {t_sequential:.1f} | {t_sequential / t_batched:.2f}x | {b / t_batched:.2f} | {difference:.1e} |")
    if duration_s is None:
        mixed_lengths(noise)


def mixed_lengths(noise) -> None:
    scenarios = [mocap_scenario(duration_s=10.0, seed=seed) for seed in range(3)] + [mocap_scenario(duration_s=40.0, seed=9)]
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    default_ratio = mocap._BATCH_LENGTH_RATIO
    try:
        mocap._BATCH_LENGTH_RATIO = 0.0
        t_padded, padded = timed(lambda: calibrate_imu_to_mocap(sequences, noise, batched=True))
    finally:
        mocap._BATCH_LENGTH_RATIO = default_ratio
    t_grouped, grouped = timed(lambda: calibrate_imu_to_mocap(sequences, noise, batched=True))
    t_sequential, sequential = timed(lambda: calibrate_imu_to_mocap(sequences, noise, batched=False))
    difference = max(float((x.T_body_imu - y.T_body_imu).abs().max()) for r in (padded, grouped) for x, y in zip(r, sequential))
    print("\nthree 10 s sequences and one of 40 s")
    print("| one padded batch (s) | batches of similar lengths (s) | sequential (s) | max |ΔT_body_imu| |")
    print("|---:|---:|---:|---:|")
    print(f"| {t_padded:.1f} | {t_grouped:.1f} | {t_sequential:.1f} | {difference:.1e} |")


if __name__ == "__main__":
    arguments = sys.argv[1:]
    duration = None
    if "--duration" in arguments:
        i = arguments.index("--duration")
        duration = float(arguments[i + 1])
        del arguments[i : i + 2]
    main([int(a) for a in arguments] or [1, 2, 4, 8], duration)
