"""A one-page PNG report of a camera-IMU calibration: the IMU fit, the residuals per frame, the biases.

Needs matplotlib (the ``plot`` extra); :func:`write_calibration_report` returns None without it.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ._figures import save_figure
from .calibration import CameraImuCalibration, data_margin_s
from .records import ImuMeasurements, TargetObservations
from .residuals import ReprojectionResidual

__all__ = ["per_frame_rms", "write_calibration_report"]


def write_calibration_report(
    result: CameraImuCalibration, imu: ImuMeasurements, observations: TargetObservations, path: str | Path, *, title: str = ""
) -> Path | None:
    """Plot the gyroscope and accelerometer against the calibrated spline's prediction, the RMS
    reprojection error of every frame, and the estimated biases, into one PNG.

    Args:
        result: what :func:`~torchspline.calibration.calibrate_camera_imu` returned.
        imu: the IMU samples it was given (those its mask marks absent are not plotted).
        observations: the target observations it was given.
        path: the PNG to write (written to a temporary name, then renamed).
        title: a title line.

    Returns:
        The path written, or None when matplotlib is not installed.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    trajectory, rig = result.trajectory, result.rig
    start, end = trajectory.time_range
    margin = data_margin_s(trajectory.dt)  # where the calibration used no data
    start, end = start + margin, end - margin
    imu = imu.present()  # the samples the calibration used
    keep = (imu.t_s - result.imu.timeshift.detach() > start) & (imu.t_s - result.imu.timeshift.detach() < end)
    t = imu.t_s[keep]
    with torch.no_grad():
        prediction = result.imu.predict(trajectory, t)
        frame_t = observations.t_cam_s + rig.timeshift.detach()
        line = rig.line_delay.detach() * (rig.camera.resolution[1] if rig.camera.resolution else 0)
        frames = observations.select((frame_t > start) & (frame_t + line < end))
        residual = ReprojectionResidual(rig)(trajectory, frames)
        mask = frames.mask if frames.mask is not None else torch.ones(residual.shape[:-1], dtype=torch.bool)
        per_frame = per_frame_rms(residual, mask)
    fig, axes = plt.subplots(2, 2, figsize=(13, 8))
    (gyro_ax, accel_ax), (frame_ax, bias_ax) = axes
    for i, axis in enumerate("xyz"):
        gyro_ax.plot(t, imu.gyroscope[keep][:, i], color=f"C{i}", lw=0.5, alpha=0.5, label=f"measured {axis}")
        gyro_ax.plot(t, prediction.angular_velocity_imu[:, i] + result.gyroscope_bias[i], color=f"C{i}", lw=1.0, label=f"spline {axis}")
        accel_ax.plot(t, imu.accelerometer[keep][:, i], color=f"C{i}", lw=0.5, alpha=0.5)
        accel_ax.plot(t, prediction.specific_force_imu[:, i] + result.accelerometer_bias[i], color=f"C{i}", lw=1.0)
    gyro_ax.set(ylabel="gyroscope (rad/s)", xlabel="IMU time (s)", title=f"gyroscope: RMS residual {result.gyroscope_rms:.4g} rad/s")
    gyro_ax.legend(ncol=3, fontsize=7)
    accel_ax.set(
        ylabel="accelerometer (m/s²)", xlabel="IMU time (s)", title=f"accelerometer: RMS residual {result.accelerometer_rms:.4g} m/s²"
    )
    frame_ax.plot(frames.t_cam_s, per_frame, ".", ms=3)
    frame_ax.set(
        ylabel="RMS reprojection error (px)",
        xlabel="camera time (s)",
        title=f"per frame: {result.corners_used} corners, RMS {result.reprojection_rms_px:.3f} px",
    )
    labels = [f"b_g {a} (mrad/s)" for a in "xyz"] + [f"b_a {a} (cm/s²)" for a in "xyz"]
    values = torch.cat([result.gyroscope_bias * 1e3, result.accelerometer_bias * 1e2]).tolist()
    bars = bias_ax.barh(labels, values, color=["C0"] * 3 + ["C1"] * 3)
    bias_ax.bar_label(bars, fmt="%.3g", fontsize=8)
    bias_ax.axvline(0.0, color="k", lw=0.5)
    bias_ax.set(title="estimated biases")
    fig.suptitle(title or "torchspline calibrate: IMU fit, reprojection residuals and biases")
    fig.tight_layout()
    return save_figure(fig, path)


def per_frame_rms(residual: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Each frame's RMS reprojection error over its corners present, ``(F,)`` px, from residuals
    ``(F, N, 2)`` px and ``mask`` ``(F, N)``; NaN for a frame with none (not plotted, where 0 had
    plotted it as a perfect frame)."""
    count = mask.sum(-1)
    squares = torch.where(mask, residual.square().sum(-1), torch.zeros_like(residual[..., 0])).sum(-1)
    return torch.where(count > 0, (squares / count.clamp_min(1)).sqrt(), torch.full_like(squares, float("nan")))
