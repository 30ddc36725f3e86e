"""Typed measurement records: what readers produce and residuals consume.

Times are float64 seconds on the sensor's own clock, relative to a common start (readers subtract it
from the files' nanoseconds). Leading dims are batch dims (sequences); ragged data is padded and
masked (``mask`` True where a measurement exists).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from ._validation import check_shape
from .errors import ShapeError

__all__ = ["ImuMeasurements", "TargetObservations", "FeatureTracks", "MocapSequence", "stack_padded"]


def _check_time(t: torch.Tensor, name: str) -> None:
    if t.dtype != torch.float64:
        raise ShapeError(f"{name} must be float64 seconds, got dtype {t.dtype}")


def stack_padded(values: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack ``(n_i, ...)`` tensors to ``(B, max n_i, ...)``, each padded with copies of its first row,
    and the mask ``(B, max n_i)`` of its own rows."""
    length = max(v.shape[0] for v in values)
    rows = [torch.cat([v, v[:1].expand(length - v.shape[0], *v.shape[1:])]) for v in values]
    mask = torch.stack([torch.arange(length, device=v.device) < v.shape[0] for v in values])
    return torch.stack(rows), mask


class _Record:
    """``to(device)`` for the records: a copy with every tensor (and nested record) on ``device``,
    dtypes kept (times stay float64)."""

    def to(self, device: torch.device | str):
        def moved(value):
            if isinstance(value, torch.Tensor):
                return value.to(device)
            return value.to(device) if isinstance(value, _Record) else value

        return dataclasses.replace(self, **{f.name: moved(getattr(self, f.name)) for f in dataclasses.fields(self)})


@dataclass
class ImuMeasurements(_Record):
    """IMU samples.

    Attributes:
        t_s: IMU timestamps, float64 seconds, ``(..., M)``.
        gyroscope: angular velocity, rad/s, ``(..., M, 3)``.
        accelerometer: specific force, m/s², ``(..., M, 3)``.
        mask: ``(..., M)`` bool, or None for all present. The calibrations and the fusion leave out the
            samples it marks absent (they start with :meth:`present`).
    """

    t_s: torch.Tensor
    gyroscope: torch.Tensor
    accelerometer: torch.Tensor
    mask: torch.Tensor | None = None

    def finite_where_masked(self, t_masked_s: torch.Tensor | float | None = None) -> ImuMeasurements:
        """A copy whose masked-out readings that are not finite are zeros (see
        :meth:`TargetObservations.finite_where_masked`: a dropped sample stored as NaN would otherwise
        reach a robust kernel's derivative, where NaN times the mask's zero stays NaN) and, with
        ``t_masked_s`` (a float, or a float64 tensor that broadcasts against ``t_s`` ``(..., M)``), whose
        masked-out times are that one: a sample marked absent because it lies outside the trajectory
        would otherwise still be evaluated there, and raise a TimeRangeError."""
        if self.mask is None:
            return self
        t_s = self.t_s if t_masked_s is None else torch.where(self.mask, self.t_s, t_masked_s)
        gyroscope, accelerometer = _finite_where_masked(self.gyroscope, self.mask), _finite_where_masked(self.accelerometer, self.mask)
        return ImuMeasurements(t_s, gyroscope, accelerometer, self.mask)

    def select(self, samples: torch.Tensor | slice) -> ImuMeasurements:
        """The samples ``samples`` (a bool mask, indices or a slice over M) of unbatched measurements."""
        mask = None if self.mask is None else self.mask[samples]
        return ImuMeasurements(self.t_s[samples], self.gyroscope[samples], self.accelerometer[samples], mask)

    def between(self, t_start_s: float, t_end_s: float) -> ImuMeasurements:
        """The unbatched samples that ``mask`` marks present with ``t_start_s <= t_s <= t_end_s``, with no mask.

        Raises:
            ShapeError: batched measurements (``t_s`` not ``(M,)``).
        """
        if self.t_s.ndim != 1:
            raise ShapeError(f"between() needs unbatched samples, t_s of shape (M,), got {tuple(self.t_s.shape)}")
        inside = (self.t_s >= t_start_s) & (self.t_s <= t_end_s)
        if self.mask is not None:
            inside = inside & self.mask
        return ImuMeasurements(self.t_s[inside], self.gyroscope[inside], self.accelerometer[inside])

    def present(self) -> ImuMeasurements:
        """The unbatched samples that ``mask`` marks present (all of them, ``self``, without a mask), with
        no mask.

        Raises:
            ShapeError: batched measurements with a mask (their rows would keep different counts).
        """
        if self.mask is None:
            return self
        if self.t_s.ndim != 1:
            raise ShapeError(f"present() needs unbatched samples, t_s of shape (M,), got {tuple(self.t_s.shape)}")
        return ImuMeasurements(self.t_s[self.mask], self.gyroscope[self.mask], self.accelerometer[self.mask])

    def __post_init__(self) -> None:
        _check_time(self.t_s, "t_s")
        m = self.t_s.shape[-1]
        check_shape(self.gyroscope, "gyroscope", ("...", m, 3))
        check_shape(self.accelerometer, "accelerometer", ("...", m, 3))
        if self.mask is not None:
            check_shape(self.mask, "mask", ("...", m), floating=False)


@dataclass
class TargetObservations(_Record):
    """Detections of known target points (world frame = target frame) in camera frames.

    Attributes:
        t_cam_s: frame timestamps on the camera clock (start of exposure of row 0), float64 s, ``(..., F)``.
        pixels: measured pixels ``(u, v)``, ``(..., F, N, 2)``; ``v`` is the image row.
        points_target: the points' coordinates in the target frame, metres, ``(..., F, N, 3)``.
        mask: ``(..., F, N)`` bool, or None for all present.
    """

    t_cam_s: torch.Tensor
    pixels: torch.Tensor
    points_target: torch.Tensor
    mask: torch.Tensor | None = None

    def finite_where_masked(self) -> TargetObservations:
        """A copy whose masked-out pixels and points that are not finite are zeros (a missing corner
        stored as NaN would otherwise reach the rows' exposure times and a robust kernel's derivative,
        where NaN times the mask's zero stays NaN). Finite ones are kept: their row sets their exposure
        time, which was inside the trajectory when they were selected, and row 0's need not be."""
        if self.mask is None:
            return self
        return dataclasses.replace(
            self, pixels=_finite_where_masked(self.pixels, self.mask), points_target=_finite_where_masked(self.points_target, self.mask)
        )

    def select(self, frames: torch.Tensor) -> TargetObservations:
        """The frames ``frames`` (a bool mask or indices over F) of unbatched observations."""
        mask = None if self.mask is None else self.mask[frames]
        return TargetObservations(self.t_cam_s[frames], self.pixels[frames], self.points_target[frames], mask)

    def __post_init__(self) -> None:
        _check_time(self.t_cam_s, "t_cam_s")
        f = self.t_cam_s.shape[-1]
        sizes = check_shape(self.pixels, "pixels", ("...", f, "N", 2))
        check_shape(self.points_target, "points_target", ("...", f, sizes["N"], 3))
        if self.mask is not None:
            check_shape(self.mask, "mask", ("...", f, sizes["N"]), floating=False)


@dataclass
class FeatureTracks(_Record):
    """Observations of unknown landmarks, each parametrised in its reference observation.

    Attributes:
        t_cam_s: observation frame times, float64 s, ``(..., O)``.
        pixels: observed pixels, ``(..., O, 2)``.
        landmark: index of the observed landmark, int64, ``(..., O)``.
        reference_t_cam_s: each landmark's reference frame time, float64 s, ``(..., L)``.
        reference_pixels: each landmark's pixel in its reference frame, ``(..., L, 2)``.
        mask: ``(..., O)`` bool, or None.
    """

    t_cam_s: torch.Tensor
    pixels: torch.Tensor
    landmark: torch.Tensor
    reference_t_cam_s: torch.Tensor
    reference_pixels: torch.Tensor
    mask: torch.Tensor | None = None

    def finite_where_masked(self) -> FeatureTracks:
        """A copy whose masked-out pixels that are not finite are zeros (see
        :meth:`TargetObservations.finite_where_masked`: a rejected observation of a frame at the
        trajectory's start, moved to row 0, was exposed before it, and the solve's TimeRangeError
        skipped both joint solves of a fusion)."""
        if self.mask is None:
            return self
        return dataclasses.replace(self, pixels=_finite_where_masked(self.pixels, self.mask))

    def select(self, observations: torch.Tensor) -> FeatureTracks:
        """The observations ``observations`` (a bool mask or indices over O) of unbatched tracks; every
        landmark's reference is kept (landmark indices keep their meaning)."""
        mask = None if self.mask is None else self.mask[observations]
        return FeatureTracks(
            self.t_cam_s[observations],
            self.pixels[observations],
            self.landmark[observations],
            self.reference_t_cam_s,
            self.reference_pixels,
            mask,
        )

    def __post_init__(self) -> None:
        _check_time(self.t_cam_s, "t_cam_s")
        _check_time(self.reference_t_cam_s, "reference_t_cam_s")
        o = self.t_cam_s.shape[-1]
        check_shape(self.pixels, "pixels", ("...", o, 2))
        check_shape(self.landmark, "landmark", ("...", o), floating=False)
        check_shape(self.reference_pixels, "reference_pixels", ("...", self.reference_t_cam_s.shape[-1], 2))
        if self.mask is not None:
            check_shape(self.mask, "mask", ("...", o), floating=False)


@dataclass
class MocapSequence(_Record):
    """One recording: IMU samples and motion-capture poses on a common time base (seconds from a start).

    Attributes:
        imu: IMU samples, ``t_s`` on the IMU clock, ``(M,)``.
        t_poses_s: pose timestamps on the mocap clock, float64 s, strictly increasing, ``(P,)``.
        T_world_body: the mocap body's poses, ``(P, 4, 4)``.
    """

    imu: ImuMeasurements
    t_poses_s: torch.Tensor
    T_world_body: torch.Tensor

    def __post_init__(self) -> None:
        count = check_shape(self.t_poses_s, "t_poses_s", ("P",), minimum={"P": 2})["P"]
        if self.t_poses_s.dtype != torch.float64:
            raise ShapeError(f"t_poses_s must be float64 seconds, got dtype {self.t_poses_s.dtype}")
        check_shape(self.T_world_body, "T_world_body", (count, 4, 4))
        if self.imu.t_s.ndim != 1:
            raise ShapeError(f"imu.t_s must have shape (M,), got {tuple(self.imu.t_s.shape)}")


def _finite_where_masked(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``values`` ``(..., n)`` with zeros where ``mask`` ``(...)`` is False and a value is not finite."""
    keep = mask.unsqueeze(-1) | torch.isfinite(values)
    return torch.where(keep, values, torch.zeros_like(values))


def present_but_not_finite(mask: torch.Tensor | None, *values: torch.Tensor) -> torch.Tensor:
    """The indices ``(K, ndim)`` (``nonzero``'s) of the entries that ``mask`` ``(...)`` marks present (None:
    every entry) where one of ``values`` ``(..., n)`` is not finite: a record's contradiction, refused by
    the calibrations with its first index."""
    finite = torch.stack([torch.isfinite(v).all(-1) for v in values]).all(0)
    present = torch.ones_like(finite) if mask is None else mask.to(finite.device)
    return (present & ~finite).nonzero()
