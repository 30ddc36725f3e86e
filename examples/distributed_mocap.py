"""Calibrate an IMU against motion capture on many sequences, sharded over processes.

Every rank simulates all sequences (distinct seeds, deterministic), calibrates its contiguous block of
them with :func:`torchspline.distributed.calibrate_imu_to_mocap_distributed`, and gets every result
back in input order; rank 0 prints, per sequence, the errors against the simulated truth (rotation of
``T_body_imu`` in degrees, clock offset in ms), then the wall time of the calibration.

Run: ``torchrun --nproc_per_node 2 examples/distributed_mocap.py [--sequences 4] [--duration 6]``, or
``python examples/distributed_mocap.py`` for one process. ``--backend nccl`` (one GPU per process) is
used when CUDA is available, gloo otherwise. ``--output results.pt`` saves rank 0's results with
:func:`torch.save`.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import torch
import torch.distributed as dist

from torchspline import MocapSequence
from torchspline.distributed import calibrate_imu_to_mocap_distributed
from torchspline.lie import log_so3
from torchspline.records import ImuMeasurements
from torchspline.sim import MIN_DURATION_S, mocap_scenario


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=4, help="number of simulated sequences (default 4)")
    parser.add_argument("--duration", type=float, default=6.0, help="length of each sequence, s (default 6)")
    parser.add_argument("--backend", choices=["gloo", "nccl"], default="gloo", help="nccl needs CUDA (default gloo)")
    parser.add_argument("--output", help="save rank 0's results to this file with torch.save")
    args = parser.parse_args(argv)
    if args.sequences < 1 or not math.isfinite(args.duration) or args.duration < MIN_DURATION_S:
        parser.error(f"expected --sequences >= 1 and a finite --duration >= {MIN_DURATION_S} s, got {args.sequences} and {args.duration}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    # torchrun sets these; a plain `python` run has none and works as one process.
    launched = "RANK" in os.environ and "WORLD_SIZE" in os.environ
    backend = "nccl" if args.backend == "nccl" and torch.cuda.is_available() else "gloo"
    if args.backend != backend and os.environ.get("RANK", "0") == "0":
        print("CUDA is not available: using the gloo backend", file=sys.stderr)
    device = torch.device("cpu")
    if backend == "nccl":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)  # all_gather_object on nccl uses the current device
    if launched:
        dist.init_process_group(backend)
    try:
        rank, world_size = (dist.get_rank(), dist.get_world_size()) if launched else (0, 1)
        scenarios = [mocap_scenario(duration_s=args.duration, seed=seed) for seed in range(1, args.sequences + 1)]
        sequences = [
            MocapSequence(
                ImuMeasurements(s.imu_data.t_s.to(device), s.imu_data.gyroscope.to(device), s.imu_data.accelerometer.to(device)),
                s.t_poses_s.to(device),
                s.T_world_body.to(device),
            )
            for s in scenarios
        ]
        start = time.perf_counter()
        results = calibrate_imu_to_mocap_distributed(sequences, scenarios[0].imu.noise, knot_spacing_s=0.05)
        wall_s = time.perf_counter() - start
        if rank == 0:
            for index, (result, scenario) in enumerate(zip(results, scenarios)):
                truth = scenario.imu
                error = torch.linalg.inv(truth.T_body_imu().detach()) @ result.T_body_imu
                rotation_deg = math.degrees(log_so3(error[:3, :3]).norm().item())
                timeshift_ms = (result.timeshift_poses_imu - truth.timeshift.item()) * 1e3
                print(
                    f"sequence {index}: rotation error {rotation_deg:.4f} deg, timeshift error {timeshift_ms:+.4f} ms, "
                    f"converged {result.solver.converged}"
                )
            print(f"wall time {wall_s:.2f} s, {len(results)} sequences, {world_size} processes, backend {backend}")
            if args.output:
                torch.save(results, args.output)
        if launched:
            # Every rank done with the group before any tears it down (CI saw rank 1, with nothing
            # left to do, abort at exit with "terminate called without an active exception" while
            # rank 0 was still printing and saving; not reproduced in 400 runs, with or without this).
            dist.barrier()
    finally:
        if launched:
            dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
