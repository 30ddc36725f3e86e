"""EuRoC imu_april as a target-free recording: the AprilGrid's corners taken as feature tracks.

No feature tracker is part of torchspline and ``../shared`` holds no images, so this checks the
target-free back end (``torchspline fuse``) on real data with the grid's detected corners as tracks of
unknown landmarks (track id = 4 tag id + corner index; the target's geometry is not given). It writes,
into ``--output``:

- ``imu0.csv`` and ``tracks.csv``: the IMU samples and the tracks from ``--start`` seconds on;
- ``camchain.yaml``: cam0's intrinsics with the published ``T_cam_imu`` (``reference.yaml``), time shift 0;
- ``truth.txt``: the reference trajectory, TUM: each frame's camera pose from the target
  (:func:`torchspline.target_poses.target_poses_pnp`) with the published extrinsic, the IMU's pose
  in the target frame;
- ``grid.csv``: each track's corner in the target frame (``track_id,x,y,z``, metres), to compare the
  fused landmarks with.

Then::

    python examples/euroc_corners_as_tracks.py --output out/april_tracks
    .venv/bin/torchspline fuse --imu out/april_tracks/imu0.csv --tracks out/april_tracks/tracks.csv \\
        --camera out/april_tracks/camchain.yaml --imu-config ../shared/data/euroc/imu_april/imu.yaml \\
        --output out/april_tracks/trajectory.txt --truth out/april_tracks/truth.txt

(docs/benchmarks.md, "Target-free fusion", has the figures; ``tests/test_euroc.py`` runs the last 20 s.)
"""

from __future__ import annotations

import argparse
import gzip
from pathlib import Path

import torch
import yaml

from torchspline import io
from torchspline.target_poses import target_poses_pnp

APRIL = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc" / "imu_april"


def write_recording(output: Path, data: Path = APRIL, start_s: float = 0.0) -> dict[str, Path]:
    """Write the files listed in the module docstring into ``output`` (created if missing); returns their
    paths by name (``imu``, ``tracks``, ``camchain``, ``truth``, ``grid``)."""
    output.mkdir(parents=True, exist_ok=True)
    names = {"imu": "imu0.csv", "tracks": "tracks.csv", "camchain": "camchain.yaml", "truth": "truth.txt", "grid": "grid.csv"}
    paths = {name: output / file for name, file in names.items()}
    recording = io.read_calibration_recording(data / "imu0.csv.gz", data / "cam0_corners.csv.gz", data / "camchain.yaml", data / "imu.yaml")
    last_frame_s = float(recording.observations.t_cam_s[-1])
    if not 0.0 <= start_s < last_frame_s - 1.0:
        raise SystemExit(
            f"--start must lie in [0, {last_frame_s - 1.0:.1f}) s (a second of frames before the recording's last), got {start_s}"
        )
    first_ns = recording.start_ns + round(start_s * 1e9)
    with gzip.open(data / "imu0.csv.gz", "rt") as source, paths["imu"].open("w") as target:
        target.writelines(line for line in source if line.startswith("#") or int(line.split(",", 1)[0]) >= first_ns)
    grid: dict[int, str] = {}
    with gzip.open(data / "cam0_corners.csv.gz", "rt") as source, paths["tracks"].open("w") as target:
        target.write("#timestamp [ns],track_id,u,v\n")
        for line in source:
            if line.startswith("#"):
                continue
            stamp, tag, corner, u, v, x, y, z = line.strip().split(",")
            if int(stamp) >= first_ns:
                track = 4 * int(tag) + int(corner)
                grid[track] = f"{x},{y},{z}"
                target.write(f"{stamp},{track},{u},{v}\n")
    paths["grid"].write_text("#track_id,x [m],y [m],z [m]\n" + "".join(f"{track},{grid[track]}\n" for track in sorted(grid)))
    chain = yaml.safe_load((data / "camchain.yaml").read_text())
    T_cam_imu = yaml.safe_load((data / "reference.yaml").read_text())["T_cam_imu"]
    chain["cam0"] |= {"T_cam_imu": T_cam_imu, "timeshift_cam_imu": 0.0}
    paths["camchain"].write_text(yaml.safe_dump(chain))
    frames = (recording.observations.t_cam_s >= start_s).nonzero().squeeze(-1)
    T_cam_target, ok, _ = target_poses_pnp(recording.observations.select(frames), recording.camera.camera)
    T_target_imu = torch.linalg.inv(T_cam_target[ok]) @ torch.tensor(T_cam_imu, dtype=torch.float64)
    io.write_tum(paths["truth"], recording.observations.t_cam_s[frames][ok], T_target_imu, start_ns=recording.start_ns)
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--output", type=Path, required=True, help="folder for the files")
    parser.add_argument("--data", type=Path, default=APRIL, help=f"the imu_april folder (default {APRIL})")
    parser.add_argument("--start", type=float, default=0.0, help="seconds into the recording to start at (default 0)")
    args = parser.parse_args()
    for name, path in write_recording(args.output, args.data, args.start).items():
        print(f"{name}: {path}")


if __name__ == "__main__":
    main()
