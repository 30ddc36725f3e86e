"""Gravity and attitude from the IMU alone, the first of the starting points of :mod:`torchspline.fusion`."""

from __future__ import annotations

import math

import torch

from .._preintegration import (
    _prefix_products,
)
from .._validation import check_positive, check_shape
from ..errors import ShapeError, TorchsplineError
from ..lie import exp_so3
from ..records import ImuMeasurements

__all__ = ["FusionInitialisationError", "gravity_in_imu", "attitude_from_gravity"]


class FusionInitialisationError(TorchsplineError):
    """The data cannot give a starting point (too few samples in the window, no usable track)."""


@torch.no_grad()
def gravity_in_imu(
    imu: ImuMeasurements,
    *,
    window_s: float = 1.0,
    start_s: float | None = None,
    gyroscope_bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """Gravity in the IMU frame at the first sample of a window, from the averaged accelerometer.

    Args:
        imu: unbatched IMU samples, ``t_s`` ``(M,)`` strictly increasing.
        window_s: length of the averaging window, s (longer averages out more of the motion).
        start_s: the window's start; None for the first sample.
        gyroscope_bias: subtracted from the gyroscope before integrating, ``(3,)``; None for zero.

    Returns:
        Gravity at the window's first sample, in that sample's IMU frame, m/s², ``(3,)``.

    Raises:
        ShapeError: batched samples or a bias of the wrong shape.
        FusionInitialisationError: fewer than 2 samples in the window.

    Example:
        >>> t = torch.arange(0.0, 1.0, 0.005, dtype=torch.float64)
        >>> still = ImuMeasurements(t, torch.zeros(200, 3, dtype=torch.float64),
        ...                         torch.tensor([0.0, 9.81, 0.0], dtype=torch.float64).expand(200, 3))
        >>> gravity_in_imu(still) + 0.0
        tensor([ 0.0000, -9.8100,  0.0000], dtype=torch.float64)
    """
    if imu.t_s.ndim != 1:
        raise ShapeError(f"imu.t_s must have shape (M,) (unbatched samples), got {tuple(imu.t_s.shape)}")
    window_s = check_positive(window_s, "window_s", " of seconds", TorchsplineError)
    start = float(imu.t_s[0]) if start_s is None else float(start_s)
    window = _window_samples(imu, start, start + window_s, 2)
    t, gyroscope, accelerometer, count = window.t_s, window.gyroscope, window.accelerometer, len(window.t_s)
    if gyroscope_bias is not None:
        check_shape(gyroscope_bias, "gyroscope_bias", (3,))
        gyroscope = gyroscope - gyroscope_bias
    # R_0k by integrating the gyroscope (midpoint rule), then the rotated average of the specific force.
    increments = exp_so3(0.5 * (gyroscope[1:] + gyroscope[:-1]) * (t[1:] - t[:-1]).unsqueeze(-1))
    rotation = _prefix_products(increments)  # R_0k, k = 1 ... count - 1
    total = accelerometer[0] + (rotation @ accelerometer[1:].unsqueeze(-1)).squeeze(-1).sum(0)
    return -total / count


def _window_samples(imu: ImuMeasurements, t_start_s: float, t_end_s: float, minimum: int) -> ImuMeasurements:
    """:meth:`~torchspline.records.ImuMeasurements.between`, at least ``minimum`` samples of them.

    Raises:
        FusionInitialisationError: fewer samples.
    """
    window = imu.between(t_start_s, t_end_s)
    if len(window.t_s) < minimum:
        raise FusionInitialisationError(f"expected at least {minimum} IMU samples in [{t_start_s}, {t_end_s}] s, got {len(window.t_s)}")
    return window


def attitude_from_gravity(gravity_imu: torch.Tensor) -> torch.Tensor:
    r"""The smallest rotation ``R_world_imu`` that takes ``gravity_imu`` to :math:`(0, 0, -|g|)`.

    With :math:`u = -g / |g|` (up, in the IMU frame) and :math:`e_z` the world's up, it is the rotation
    about :math:`u \times e_z` by the angle between them; for :math:`u = -e_z` (upside down) it is the
    half turn about x. Yaw about the world's z is thereby zero in the sense of this smallest rotation.

    Args:
        gravity_imu: gravity in the IMU frame, ``(..., 3)``, non-zero.

    Returns:
        ``R_world_imu``, ``(..., 3, 3)``.

    Raises:
        ShapeError: a wrong shape, or a zero or non-finite gravity.

    Example:
        >>> R_world_imu = attitude_from_gravity(torch.tensor([0.0, -9.81, 0.0], dtype=torch.float64))
        >>> (R_world_imu @ torch.tensor([0.0, -9.81, 0.0], dtype=torch.float64)).round(decimals=6) + 0.0
        tensor([ 0.0000,  0.0000, -9.8100], dtype=torch.float64)
    """
    check_shape(gravity_imu, "gravity_imu", ("...", 3))
    norm = gravity_imu.norm(dim=-1, keepdim=True)
    if not bool((torch.isfinite(norm) & (norm > 0)).all()):
        raise ShapeError("gravity_imu must be finite and non-zero")
    up = -gravity_imu / norm
    axis = torch.stack([up[..., 1], -up[..., 0], torch.zeros_like(up[..., 0])], -1)  # up x e_z
    sine, cosine = axis.norm(dim=-1, keepdim=True), up[..., 2:]
    angle = torch.atan2(sine, cosine)
    # Below this sine the axis is ill-defined: aligned (angle ~ 0, no rotation) or opposed (a half turn).
    tiny = sine < 1e-12
    rotation_vector = torch.where(tiny, torch.zeros_like(axis), axis * (angle / torch.where(tiny, torch.ones_like(sine), sine)))
    half_turn = torch.tensor([math.pi, 0.0, 0.0], dtype=gravity_imu.dtype, device=gravity_imu.device)
    rotation_vector = torch.where(tiny & (cosine < 0), half_turn.expand_as(axis), rotation_vector)
    return exp_so3(rotation_vector)
