"""Target-free fusion of simulated recordings: the rolling-shutter model against the global-shutter one.

For each seed, a handheld rig in a room (:func:`torchspline.sim_tracks.tracks_scenario`: EuRoC-like
camera at 20 Hz, 30 µs/row rolling shutter unless ``--global-data``, 0.5 px pixel noise, a 200 Hz IMU
with constant biases) is fused from its feature tracks and IMU samples alone
(:func:`torchspline.fuse.fuse_tracks`, the camchain's calibration held), once modelling the rows'
exposure times and once with every row at the frame time. The absolute trajectory error is taken at
the camera frames after an SE(3) alignment (as ``evo_ape tum --align``).

    python examples/rolling_vs_global.py --duration 20 --seeds 0 1 [--outlier-fraction 0.05] [--plot DIR]

prints one line per fit, ``seed S data D model M: ATE X mm (initialisation Y mm), T s``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from torchspline.fuse import frame_poses, fuse_tracks
from torchspline.metrics import align_positions
from torchspline.sim_tracks import tracks_scenario


def ate_mm(trajectory, truth, t_s: torch.Tensor) -> float:
    with torch.no_grad():
        start, end = trajectory.time_range
        t_s = t_s[(t_s >= start) & (t_s <= end)]
        estimate = trajectory.evaluate(t_s, derivatives=0).pose[:, :3, 3]
        true = truth.evaluate(t_s, derivatives=0).pose[:, :3, 3]
    return align_positions(estimate, true).rms_m * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=20.0, help="seconds (default 20)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--outlier-fraction", type=float, default=0.0)
    parser.add_argument("--global-data", action="store_true", help="simulate a global shutter (then only its model is fitted)")
    parser.add_argument("--plot", help="folder for a plot of each fit against the truth")
    args = parser.parse_args()
    models = [False] if args.global_data else [True, False]
    for seed in args.seeds:
        scenario = tracks_scenario(
            duration_s=args.duration, rolling_shutter=not args.global_data, seed=seed, outlier_fraction=args.outlier_fraction
        )
        for rolling in models:
            start = time.perf_counter()
            fusion = fuse_tracks(scenario.imu_data, scenario.observations, scenario.rig, scenario.imu.noise, rolling_shutter=rolling)
            elapsed = time.perf_counter() - start
            t_imu, poses = frame_poses(fusion, scenario.t_cam_s)
            with torch.no_grad():
                truth = scenario.trajectory.evaluate(t_imu, derivatives=0).pose
            ate = align_positions(poses[:, :3, 3], truth[:, :3, 3]).rms_m * 1e3
            initial = ate_mm(fusion.initial.trajectory, scenario.trajectory, t_imu)
            data = "global" if args.global_data else "rolling"
            model = "rolling" if rolling else "global"
            print(f"seed {seed} data {data} model {model}: ATE {ate:.2f} mm (initialisation {initial:.2f} mm), {elapsed:.0f} s", flush=True)
            if args.plot:
                from torchspline.trajectory_plot import write_trajectory_plot

                folder = Path(args.plot)
                folder.mkdir(parents=True, exist_ok=True)
                write_trajectory_plot(
                    folder / f"seed{seed}-{data}-data-{model}-model.png", t_imu, poses[:, :3, 3], truth[:, :3, 3],
                    title=f"seed {seed}, {data}-shutter data, {model}-shutter model",
                )  # fmt: skip


if __name__ == "__main__":
    main()
