"""Batched against sequential IMU-to-mocap fits: throughput against the number of sequences B.

Work: B simulated mocap recordings (``torchspline.sim.mocap_scenario``, 10 s each, 100 Hz poses,
200 Hz IMU, different seeds), fitted by ``calibrate_imu_to_mocap`` end to end (spline fit to the poses,
initialisation, three Levenberg-Marquardt rounds) in one batched solve and one sequence after
another: after a warm-up fit of one sequence both ways, three rounds of each, the two alternating
(which goes first alternates too), their medians; the benchmark fails unless both give the same
answers (``T_body_imu`` to 1e-8, the time shift to 1e-9 s).

Then sequences of different lengths (three of 10 s, one of 40 s): one padded batch, the default
batches of similar lengths (``mocap._BATCH_LENGTH_RATIO``) and one sequence after another.

With ``--phases`` instead: where the time of B sequences goes, in one process after a warm-up
fit. The two phases of ``calibrate_imu_to_mocap`` (``mocap._prepare``: the pose splines and the IMU
initialisation; ``mocap._solve``: the Levenberg-Marquardt rounds) are timed for the B sequences in one
batch and for each sequence alone (medians of 3 after a warm-up call each). With T1 the mean time
of one sequence alone and TB that of the batch, the model TB = F + B V, T1 = F + V splits each phase
into the work a batch shares (F: Python, dispatch, per-call set-up) and the work of each sequence (V:
the rows' arithmetic); the speed-up B (F + V) / (F + B V) reaches 4 at B = 8 only where F >= 6 V.

Run: ``python benchmarks/batched_fit.py [B ...] [--duration S] [--phases]`` (default 1 2 4 8, 10 s;
with ``--duration`` the recordings last S seconds and the mixed-length case is left out; with
``--phases`` the largest B only).
"""

from __future__ import annotations

import inspect
import statistics
import sys

import torch
from common import cpu_name, median_of, timed

from torchspline import MocapSequence, calibrate_imu_to_mocap, mocap
from torchspline.sim import mocap_scenario


def main(sizes: list[int], duration_s: float | None = None) -> None:
    print(f"{cpu_name()}, {torch.get_num_threads()} threads, torch {torch.__version__}, {duration_s or 10.0:g} s sequences")
    scenarios = [mocap_scenario(duration_s=duration_s or 10.0, seed=seed) for seed in range(max(sizes))]
    noise = scenarios[0].imu.noise
    all_sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    for batched in (True, False):  # warm-up: the C loops' first calls, the allocator's first buffers
        calibrate_imu_to_mocap(all_sequences[:1], noise, batched=batched)
    print("| B | batched (s) | sequential (s) | speed-up | batched sequences/s | max |ΔT_body_imu| |")
    print("|---:|---:|---:|---:|---:|---:|")
    for b in sizes:
        sequences = all_sequences[:b]
        times: dict[bool, list[float]] = {True: [], False: []}
        answers: dict[bool, list] = {}
        for round_ in range(3):
            for batched in (True, False) if round_ % 2 == 0 else (False, True):
                seconds, answers[batched] = timed(lambda: calibrate_imu_to_mocap(sequences, noise, batched=batched))  # noqa: B023
                times[batched].append(seconds)
        difference = check_same_answers(answers[True], answers[False])
        t_batched, t_sequential = statistics.median(times[True]), statistics.median(times[False])
        print(f"| {b} | {t_batched:.2f} | {t_sequential:.2f} | {t_sequential / t_batched:.2f}x | {b / t_batched:.2f} | {difference:.1e} |")
    if duration_s is None:
        mixed_lengths(noise)


def check_same_answers(batched: list, sequential: list) -> float:
    """The largest ``T_body_imu`` difference of two lists of results; SystemExit where they disagree
    (``T_body_imu`` beyond 1e-8, the time shift beyond 1e-9 s)."""
    difference = max(float((x.T_body_imu - y.T_body_imu).abs().max()) for x, y in zip(batched, sequential, strict=True))
    shift = max(abs(x.timeshift_poses_imu - y.timeshift_poses_imu) for x, y in zip(batched, sequential))
    if difference > 1e-8 or shift > 1e-9:
        raise SystemExit(f"batched and sequential answers differ: T_body_imu by {difference:.1e}, the time shift by {shift:.1e} s")
    return difference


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
    difference = max(check_same_answers(r, sequential) for r in (padded, grouped))
    print("\nthree 10 s sequences and one of 40 s")
    print("| one padded batch (s) | batches of similar lengths (s) | sequential (s) | max |ΔT_body_imu| |")
    print("|---:|---:|---:|---:|")
    print(f"| {t_padded:.1f} | {t_grouped:.1f} | {t_sequential:.1f} | {difference:.1e} |")


def phases(b: int, duration_s: float) -> None:
    """The per-phase times of ``b`` sequences batched and one at a time, and their split into F and V."""
    if b < 2:
        raise SystemExit("--phases needs B of at least 2")
    print(f"{cpu_name()}, {torch.get_num_threads()} threads, torch {torch.__version__}, {duration_s:g} s sequences, B = {b}")
    scenarios = [mocap_scenario(duration_s=duration_s, seed=seed) for seed in range(b)]
    noise = scenarios[0].imu.noise
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    defaults = {name: p.default for name, p in inspect.signature(calibrate_imu_to_mocap).parameters.items()}
    knots = defaults["knot_spacing_s"]
    names = ("position_sigma_m", "rotation_sigma_rad", "gravity_magnitude", "max_iterations", "noise_rounds", "progress")
    settings = (noise, knots, *(defaults[name] for name in names))
    calibrate_imu_to_mocap(sequences[:2], noise)  # warm-up: the native loops' build, first calls
    batch = mocap._prepare(sequences, knots, list(range(b)), batched=True)
    alone = [mocap._prepare([s], knots, [i], batched=False) for i, s in enumerate(sequences)]
    times = {
        "prepare": (
            median_of(lambda: mocap._prepare(sequences, knots, list(range(b)), batched=True), 3),
            sum(median_of(lambda i=i, s=s: mocap._prepare([s], knots, [i], batched=False), 3) for i, s in enumerate(sequences)),
        ),
        "solve": (
            median_of(lambda: mocap._solve(batch, *settings), 3),
            sum(median_of(lambda p=p: mocap._solve(p, *settings), 3) for p in alone),
        ),
    }
    times["both"] = tuple(sum(t[k] for t in times.values()) for k in (0, 1))
    print("| phase | batched (s) | one at a time, sum (s) | speed-up | F, shared (s) | V, per sequence (s) |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, (batched, sequential) in times.items():
        per_sequence = (batched - sequential / b) / (b - 1)
        shared = sequential / b - per_sequence
        print(f"| {name} | {batched:.2f} | {sequential:.2f} | {sequential / batched:.2f}x | {shared:.3f} | {per_sequence:.3f} |")


if __name__ == "__main__":
    arguments = sys.argv[1:]
    duration = None
    if "--duration" in arguments:
        i = arguments.index("--duration")
        duration = float(arguments[i + 1])
        del arguments[i : i + 2]
    if "--phases" in arguments:
        arguments.remove("--phases")
        phases(max([int(a) for a in arguments] or [8]), duration or 10.0)
    else:
        main([int(a) for a in arguments] or [1, 2, 4, 8], duration)
