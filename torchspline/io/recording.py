"""The inputs of a camera-IMU calibration, and of an IMU-to-mocap calibration, read together on one time base."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from ..imu import ImuNoise
from ..records import FeatureTracks, ImuMeasurements, MocapSequence, TargetObservations
from .errors import InputFileError
from .kalibr import CamchainEntry, read_camchain_entry, read_imu_yaml
from .measurements import read_corners_csv, read_imu_csv, relative_seconds
from .tracks import read_repeated_tracks_csv
from .trajectory import read_poses

__all__ = ["CalibrationRecording", "read_calibration_recording", "read_mocap_recording", "FusionRecording", "read_fusion_recording"]


@dataclass
class CalibrationRecording:
    """What :func:`read_calibration_recording` returns.

    Attributes:
        imu: IMU samples, seconds since ``start_ns``.
        observations: corner detections, seconds since ``start_ns``.
        camera: the camchain entry (its ``camera`` is the :class:`~torchspline.camera.CameraModel`).
        noise: the IMU noise densities.
        start_ns: the earliest timestamp of either file, the time base of both records.
        imu_samples: number of IMU rows.
        corners: number of corner rows.
    """

    imu: ImuMeasurements
    observations: TargetObservations
    camera: CamchainEntry
    noise: ImuNoise
    start_ns: int
    imu_samples: int
    corners: int


# IMU samples at least within the other sensor's time span: fewer left the fits failing on an internal
# shape check, with no file named.
_MIN_OVERLAPPING_SAMPLES = 3


def _check_overlap(imu: str | Path, t_imu_ns: torch.Tensor, other: str | Path, what: str, first_ns: int, last_ns: int) -> None:
    """An InputFileError where the IMU samples ``t_imu_ns`` (int64, increasing) and the other file's
    ``what`` (from ``first_ns`` to ``last_ns``) do not overlap in time, or overlap by under 3 samples."""
    if int(t_imu_ns[-1]) < first_ns or last_ns < int(t_imu_ns[0]):
        raise InputFileError(str(other), f"its {what} do not overlap in time with the IMU samples of {Path(imu).name}")
    inside = int(((t_imu_ns >= first_ns) & (t_imu_ns <= last_ns)).sum())
    if inside < _MIN_OVERLAPPING_SAMPLES:
        raise InputFileError(
            str(imu),
            f"expected at least {_MIN_OVERLAPPING_SAMPLES} IMU samples within the time span of the {what} of {Path(other).name}, "
            f"got {inside}",
        )


def read_calibration_recording(imu: str | Path, corners: str | Path, camchain: str | Path, imu_config: str | Path) -> CalibrationRecording:
    """Read the IMU csv, the corner csv, the camchain and the imu.yaml of a calibration.

    Raises:
        InputFileError: a bad file (naming it and the line), or IMU and corners that do not overlap in time.
    """
    samples = read_imu_csv(imu)
    frames = read_corners_csv(corners)
    entry = read_camchain_entry(camchain)
    noise = read_imu_yaml(imu_config)
    _check_overlap(imu, samples.t_ns, corners, "frames", int(frames.t_ns[0]), int(frames.t_ns[-1]))
    start_ns = min(int(samples.t_ns[0]), int(frames.t_ns[0]))
    return CalibrationRecording(
        samples.to_measurements(start_ns),
        frames.to_observations(start_ns),
        entry,
        noise,
        start_ns,
        len(samples.t_ns),
        int(frames.mask.sum()),
    )


def read_mocap_recording(imu: str | Path, poses: str | Path) -> tuple[MocapSequence, int]:
    """Read an IMU csv and a motion-capture trajectory (EuRoC ground truth or TUM) of one recording.

    Returns:
        The sequence, times in seconds from its start, and that start (int64 ns, the earlier first sample).

    Raises:
        InputFileError: a bad file (naming it and the line), or IMU and poses that do not overlap in time.
    """
    samples = read_imu_csv(imu)
    trajectory = read_poses(poses)
    if len(trajectory.t_ns) < 2:
        raise InputFileError(str(poses), f"expected at least 2 poses, got {len(trajectory.t_ns)}")
    _check_overlap(imu, samples.t_ns, poses, "poses", int(trajectory.t_ns[0]), int(trajectory.t_ns[-1]))
    start_ns = min(int(samples.t_ns[0]), int(trajectory.t_ns[0]))
    sequence = MocapSequence(samples.to_measurements(start_ns), relative_seconds(trajectory.t_ns, start_ns), trajectory.T_world_body)
    return sequence, start_ns


@dataclass
class FusionRecording:
    """What :func:`read_fusion_recording` returns.

    Attributes:
        imu: IMU samples, seconds since ``start_ns``.
        tracks: the feature tracks (tracks observed once dropped), seconds since ``start_ns``.
        camera: the camchain entry.
        noise: the IMU noise densities.
        start_ns: the earliest timestamp of either file.
        frame_t_cam_s: the distinct frame times of the tracks file, seconds since ``start_ns``, ``(F,)``.
        track_ids: the file's id of each landmark of ``tracks``, int64 ``(L,)``.
    """

    imu: ImuMeasurements
    tracks: FeatureTracks
    camera: CamchainEntry
    noise: ImuNoise
    start_ns: int
    frame_t_cam_s: torch.Tensor
    track_ids: torch.Tensor


def read_fusion_recording(imu: str | Path, tracks: str | Path, camchain: str | Path, imu_config: str | Path) -> FusionRecording:
    """Read the IMU csv, the feature-track csv, the camchain and the imu.yaml of a target-free fusion.

    Raises:
        InputFileError: a bad file (naming it and the line), no track observed twice, or IMU samples and
            tracks that do not overlap in time.
    """
    samples = read_imu_csv(imu)
    rows = read_repeated_tracks_csv(tracks)
    entry = read_camchain_entry(camchain)
    noise = read_imu_yaml(imu_config)
    first, last = int(rows.t_ns.min()), int(rows.t_ns.max())
    _check_overlap(imu, samples.t_ns, tracks, "frames", first, last)
    start_ns = min(int(samples.t_ns[0]), first)
    return FusionRecording(
        samples.to_measurements(start_ns),
        rows.to_feature_tracks(start_ns),
        entry,
        noise,
        start_ns,
        relative_seconds(torch.unique(rows.t_ns), start_ns),
        rows.track_ids(),
    )
