"""Camera-IMU calibration: initialisation from raw data, then the joint Spline Fusion refinement.

:func:`calibrate_camera_imu` is the Python API behind ``torchspline calibrate``:

1. :func:`~torchspline.initialisation.initialise_camera_imu` — PnP poses, a camera spline, the clock
   offset by cross-correlation, the rotation extrinsic from angular velocities, gravity and biases.
2. An IMU trajectory ``T_world_imu`` in IMU time, fitted by least squares to the camera spline moved
   by the initial extrinsic and clock offset.
3. Levenberg-Marquardt (:mod:`torchspline.solvers.lm`) on the reprojection errors of every corner
   (Huber-robustified) and every gyroscope and accelerometer sample, over the trajectory, ``T_cam_imu``,
   ``timeshift_cam_imu``, the line delay (rolling shutter), gravity and constant biases.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from ._validation import check_positive
from .camera import CameraModel
from .errors import InitialisationError
from .fit import fit_pose_spline
from .imu import STANDARD_GRAVITY, ConstantBias, Gravity, ImuModel, ImuNoise
from .initialisation import InitialCalibration, initialise_camera_imu
from .records import ImuMeasurements, TargetObservations, present_but_not_finite
from .residuals import Huber, ImuResidual, ReprojectionResidual, SplineFusionObjective, imu_term, target_term
from .rig import CameraRig
from .solvers.covariance import GlobalCovariance, global_covariance, pose_standard_deviations
from .solvers.lm import SolverResult, levenberg_marquardt
from .spline import SE3Spline
from .time_alignment import _between_poses

__all__ = [
    "CameraImuCalibration",
    "RowTimeCheck",
    "calibrate_camera_imu",
    "data_margin_s",
    "non_finite_warnings",
    "rig_imu_standard_deviations",
    "standard_deviations_summary",
]

# Target corners (of whole frames) and IMU samples per solver term.
_CHUNK_CORNERS = 32768
_CHUNK_IMU_SAMPLES = 4096


def data_margin_s(knot_spacing_s: float) -> float:
    """Seconds at either end of a trajectory that the joint solves leave without data: room for the
    clock offset to move during the solve without a sample leaving the spline."""
    return max(0.05, 2 * knot_spacing_s)


@dataclass(frozen=True)
class RowTimeCheck:
    """How much of a global-shutter calibration's reprojection error a rolling shutter would explain.

    With the fitted trajectory and extrinsic held, the pixel residuals ``r`` (px, the used corners) are
    regressed on their derivatives in the line delay ``g_l`` (each row exposed ``line_delay * v`` after
    row 0) and in the time shift ``g_t`` (every row alike): ``r ≈ g_l l + g_t t``, by linear least
    squares. A rolling shutter fitted as a global one leaves residuals that follow the image row; the
    time shift takes their mean row's part, so only ``l``'s own share is counted.

    Attributes:
        explained_px: the RMS per corner (px) of the residual that ``l`` removes beyond ``t`` alone.
        z: ``l`` over its standard error (the residuals' RMS as their noise).
    """

    explained_px: float
    z: float

    def suggests_rolling_shutter(self) -> bool:
        """True where a line delay explains at least :data:`ROW_TIME_EXPLAINED_PX` px RMS, at least
        :data:`ROW_TIME_Z` standard errors from zero."""
        return self.explained_px >= ROW_TIME_EXPLAINED_PX and abs(self.z) >= ROW_TIME_Z


# The thresholds of RowTimeCheck.suggests_rolling_shutter. Measured: simulated 12 s recordings of the
# demo's 30 us/row rolling shutter (0.3 px corner noise) calibrated as global shutter explain 0.21 and
# 0.09 px at z = 48 and 24 (seeds 0, 1); the same recordings' global-shutter twins 0.0002-0.0008 px at
# z below 0.3, and EuRoC imu_april (a global shutter, 72 s, real data) 0.010 px at z = 7.
ROW_TIME_EXPLAINED_PX = 0.03
ROW_TIME_Z = 10.0


@dataclass
class CameraImuCalibration:
    """The result of :func:`calibrate_camera_imu`.

    Attributes:
        T_cam_imu: ``(4, 4)``, maps IMU-frame points into the camera frame.
        timeshift_cam_imu: seconds, ``t_imu = t_cam + timeshift``.
        line_delay: seconds per row (0 for a global-shutter calibration).
        gyroscope_bias: rad/s, ``(3,)``.
        accelerometer_bias: m/s², ``(3,)``.
        gravity_world: free-fall acceleration in the target frame, m/s², ``(3,)``.
        reprojection_rms_px: RMS reprojection error over the used corners, px.
        gyroscope_rms: RMS gyroscope residual, rad/s.
        accelerometer_rms: RMS accelerometer residual, m/s².
        trajectory: the fitted ``T_world_imu`` spline.
        rig: the calibrated camera rig.
        imu: the calibrated IMU model.
        solver: the solver's report.
        initial: the initialisation.
        corners_used: corner observations in the refinement.
        imu_samples_used: IMU samples in the refinement.
        row_time_check: for a global-shutter calibration, how much a rolling shutter would explain
            (:class:`RowTimeCheck`); None for a rolling-shutter one.
        covariance: the estimated globals' formal covariance, the trajectory marginalised
            (:func:`~torchspline.solvers.global_covariance`; as good as ``sigma_px`` and the IMU's noise
            densities, and optimistic for real data's correlated errors).
        standard_deviations: the formal standard deviations from it, by name:
            ``T_cam_imu_rotation_rad`` ``(3,)`` (about the camera's axes), ``T_cam_imu_translation_m``
            ``(3,)`` (of ``T_cam_imu``'s translation, the IMU's origin in the camera frame),
            ``timeshift_cam_imu_s`` ``()``, ``line_delay_s_per_row`` ``()`` (rolling shutter only),
            ``gyroscope_bias_rad_s`` ``(3,)``, ``accelerometer_bias_m_s2`` ``(3,)``. On 8 simulated 12 s
            recordings the errors of ``T_cam_imu`` and the time shift were 1.00 of them (RMS).
    """

    T_cam_imu: torch.Tensor
    timeshift_cam_imu: float
    line_delay: float
    gyroscope_bias: torch.Tensor
    accelerometer_bias: torch.Tensor
    gravity_world: torch.Tensor
    reprojection_rms_px: float
    gyroscope_rms: float
    accelerometer_rms: float
    trajectory: SE3Spline
    rig: CameraRig
    imu: ImuModel
    solver: SolverResult
    initial: InitialCalibration
    corners_used: int
    imu_samples_used: int
    row_time_check: RowTimeCheck | None = None
    covariance: GlobalCovariance | None = None
    standard_deviations: dict[str, torch.Tensor] | None = None

    def standard_deviations_summary(self) -> str:
        """The formal standard deviations in one line (:func:`standard_deviations_summary`)."""
        return standard_deviations_summary(self.standard_deviations)

    @property
    def warnings(self) -> list[str]:
        """Signs that the calibration may be poor, one line each (empty when there are none): a solve
        that did not converge, a recording too short to pin the time shift down (a simulated 1.9 s
        of frames gave it 34 ms off; Kalibr's advice is a minute of motion), or a global-shutter
        calibration whose residuals follow the image row (:class:`RowTimeCheck`), or formal standard
        deviations that could not be computed (:func:`non_finite_warnings`)."""
        found = [] if self.solver.converged else [f"the solve did not converge ({self.solver.reason})"]
        start, end = self.trajectory.time_range
        if end - start < _SHORT_RECORDING_S:
            found.append(
                f"the trajectory spans {end - start:.1f} s, under {_SHORT_RECORDING_S:g} s: the time shift and the extrinsic "
                "may be poorly determined"
            )
        found += non_finite_warnings(self.standard_deviations)
        check = self.row_time_check
        if check is not None and check.suggests_rolling_shutter():
            found.append(
                f"the reprojection errors follow the image row (a line delay would explain {check.explained_px:.2f} px RMS, "
                f"z = {abs(check.z):.0f}): the camera may have a rolling shutter; calibrate with rolling_shutter=True "
                "(--rolling-shutter)"
            )
        return found


# A recording shorter than this gets a warning (CameraImuCalibration.warnings).
_SHORT_RECORDING_S = 10.0


def calibrate_camera_imu(
    imu: ImuMeasurements,
    observations: TargetObservations,
    camera: CameraModel,
    noise: ImuNoise,
    *,
    rolling_shutter: bool = False,
    knot_spacing_s: float = 0.1,
    initial_knot_spacing_s: float = 0.4,
    gravity_magnitude: float = STANDARD_GRAVITY,
    sigma_px: float = 1.0,
    huber_sigmas: float = 3.0,
    max_iterations: int = 20,
    progress: Callable[[int, float], None] | None = None,
    max_offset_s: float = 0.5,
) -> CameraImuCalibration:
    """Calibrate a camera to an IMU from target detections and IMU readings.

    Args:
        imu: IMU samples, times in seconds on the IMU clock relative to a common start; those its mask
            marks absent are left out.
        observations: target corner detections, frame times on the camera clock (same start).
        camera: intrinsics and distortion (held fixed).
        noise: the IMU's noise densities (whitening).
        rolling_shutter: estimate a line delay (row ``v`` is exposed ``line_delay * v`` after row 0).
        knot_spacing_s: knot spacing of the refined trajectory, seconds.
        initial_knot_spacing_s: knot spacing of the initialisation's camera spline; coarser, since the
            clock offset from angular-velocity correlation degrades with knots closer than ~8 frames
            (measured on simulated 20 Hz data: up to 11 ms off at 0.1 s, within 0.1 ms at 0.4 s).
        gravity_magnitude: local gravity, m/s² (the direction is estimated, the magnitude held).
        sigma_px: corner detection noise, px.
        huber_sigmas: Huber threshold of the reprojection residuals, in sigmas.
        max_iterations: Levenberg-Marquardt iterations at most.
        progress: called with (iteration, cost) after each accepted step.
        max_offset_s: the largest clock offset between camera and IMU searched, seconds (an
            InitialisationError where the data say it lies beyond).

    Returns:
        A :class:`CameraImuCalibration`.

    Raises:
        InitialisationError: too few usable frames, no time overlap, motion that does not excite
            the rotation, or a corner marked present whose pixel or target point is not finite.
    """
    _check_finite_corners(observations)
    gravity_magnitude = check_positive(gravity_magnitude, "gravity_magnitude", " of m/s^2", InitialisationError)
    imu = imu.present()
    initial = initialise_camera_imu(
        observations, camera, imu.t_s, imu.gyroscope, imu.accelerometer, knot_spacing_s=initial_knot_spacing_s, max_offset_s=max_offset_s
    )
    shift = float(initial.timeshift_cam_imu)
    cam_start, cam_end = initial.camera_spline.time_range
    margin = data_margin_s(knot_spacing_s)
    needed = 2 * margin + knot_spacing_s  # the margins and one knot interval with data
    if cam_end - cam_start < needed:
        raise InitialisationError(
            f"expected frames over more than {needed:.3f} s at knot_spacing_s = {knot_spacing_s} s (the solve leaves "
            f"{margin} s at either end without data), got {cam_end - cam_start:.3f} s: "
            "a smaller knot spacing or a longer recording"
        )
    # The IMU trajectory covers the camera spline's span moved to IMU time.
    t_samples = torch.arange(cam_start + shift, cam_end + shift, knot_spacing_s / 5, dtype=torch.float64, device=imu.t_s.device)
    # Not across a gap of the frames (as in the start): the camera spline there is an extrapolation (5
    # rad/s off in a simulated 6 s gap), and a solve from it had ended 60 deg and 2.5 m off. The knots
    # there start on the geodesic between the gap's ends instead (fit_pose_spline), for the IMU alone to
    # shape. The span's ends are as before: the solve's margins leave them out.
    t_frames = observations.t_cam_s[initial.pnp_ok].to(torch.float64)
    t_cam_samples = t_samples - shift
    outside = (t_cam_samples < t_frames[0]) | (t_cam_samples > t_frames[-1])
    t_samples = t_samples[outside | _between_poses(t_cam_samples, t_frames, initial_knot_spacing_s)]
    with torch.no_grad():
        world_imu = initial.camera_spline.evaluate((t_samples - shift).clamp(cam_start, cam_end), derivatives=0).pose
        world_imu = world_imu @ initial.T_cam_imu.to(world_imu.dtype)
    trajectory, _ = fit_pose_spline(t_samples, world_imu, dt=knot_spacing_s, spline_type=SE3Spline)
    start, end = trajectory.time_range
    frame_time = observations.t_cam_s + shift
    frames = observations.select((frame_time > start + margin) & (frame_time < end - margin))
    keep = (imu.t_s > start + margin) & (imu.t_s < end - margin)
    imu_used = imu.select(keep)
    if frames.t_cam_s.shape[-1] < 3 or imu_used.t_s.shape[-1] < 10:
        raise InitialisationError(
            f"expected frames and IMU samples inside the trajectory's margins ({margin} s at either end of "
            f"{start:.3f}-{end:.3f} s, twice knot_spacing_s = {knot_spacing_s} s), got {frames.t_cam_s.shape[-1]} of "
            f"{observations.t_cam_s.shape[-1]} frames and {imu_used.t_s.shape[-1]} IMU samples: "
            "a smaller knot spacing or a longer recording"
        )

    model = ImuModel(
        noise,
        # The direction comes from the initialisation, the magnitude is known: a free magnitude from the
        # linear fit (10.2 m/s^2 on EuRoC imu_april) would be absorbed by the biases and the extrinsic.
        gravity=Gravity(gravity_magnitude * torch.nn.functional.normalize(initial.gravity_world.to(torch.float64), dim=-1)),
        gyroscope_bias=ConstantBias(initial.gyroscope_bias.to(torch.float64)),
        accelerometer_bias=ConstantBias(initial.accelerometer_bias.to(torch.float64)),
    )
    rig = CameraRig(camera, initial.T_cam_imu, timeshift_cam_imu=shift, line_delay=0.0, estimate_line_delay=rolling_shutter)
    objective = SplineFusionObjective(
        trajectory,
        imu=ImuResidual(model),
        target=ReprojectionResidual(rig, sigma_px=sigma_px, kernel=Huber(huber_sigmas)),
    )
    # One solver term per chunk of whole frames and of IMU samples: the solver linearises one term at a
    # time, so its working memory follows the chunk rather than the recording (_CHUNK_CORNERS).
    per_term = max(1, _CHUNK_CORNERS // max(frames.pixels.shape[-2], 1))
    frame_chunks = [frames.select(slice(i, i + per_term)) for i in range(0, frames.t_cam_s.shape[-1], per_term)]
    imu_chunks = [imu_used.select(slice(i, i + _CHUNK_IMU_SAMPLES)) for i in range(0, imu_used.t_s.shape[-1], _CHUNK_IMU_SAMPLES)]
    terms = [target_term(chunk) for chunk in frame_chunks]
    terms += [imu_term(chunk) for chunk in imu_chunks]
    result = levenberg_marquardt(objective, trajectory, terms, max_iterations=max_iterations, callback=progress)
    covariance = global_covariance(objective, trajectory, terms)

    with torch.no_grad():
        plain = ReprojectionResidual(rig, sigma_px=1.0)(trajectory, frames)
        used = frames.mask if frames.mask is not None else torch.ones(plain.shape[:-1], dtype=torch.bool, device=plain.device)
        reprojection_rms = float(plain[used].square().sum(-1).mean().sqrt())
        r_gyro, r_accel = model.residuals(trajectory, imu_used.t_s, imu_used.gyroscope, imu_used.accelerometer)
        gyro_rms = float((r_gyro * noise.gyroscope_sigma).square().mean().sqrt())
        accel_rms = float((r_accel * noise.accelerometer_sigma).square().mean().sqrt())
        row_time_check = None if rolling_shutter else _row_time_check(rig, trajectory, frames, plain, used)
    return CameraImuCalibration(
        T_cam_imu=rig.T_cam_imu().detach(),
        timeshift_cam_imu=rig.timeshift.detach().item(),
        line_delay=rig.line_delay.detach().item(),
        gyroscope_bias=model.gyroscope_bias.value.detach().clone(),
        accelerometer_bias=model.accelerometer_bias.value.detach().clone(),
        gravity_world=model.gravity().detach().clone(),
        reprojection_rms_px=reprojection_rms,
        gyroscope_rms=gyro_rms,
        accelerometer_rms=accel_rms,
        trajectory=trajectory,
        rig=rig,
        imu=model,
        solver=result,
        initial=initial,
        corners_used=int(used.sum()),
        imu_samples_used=int(keep.sum()),
        row_time_check=row_time_check,
        covariance=covariance,
        standard_deviations=rig_imu_standard_deviations(covariance, rig, model),
    )


def non_finite_warnings(sigma: dict[str, torch.Tensor] | None) -> list[str]:
    """A warning (a list of one line, or empty) naming the standard deviations of ``sigma`` (by name,
    tensors of any shape) that are not finite: NaN where the Gauss-Newton matrix at the solution could
    not be factorised, infinite for a parameter no residual reads. The command lines write them as null
    (a calibration with knots finer than the IMU's samples, ``--knot-spacing 0.005`` at 200 Hz, had
    ended in an error after the whole solve and written nothing)."""
    names = [] if sigma is None else [name for name, value in sigma.items() if not bool(torch.isfinite(value).all())]
    if not names:
        return []
    return [
        f"the formal standard deviations of {', '.join(names)} are not finite (written as null): the data do not determine "
        "them at this solution, or the knots are finer than the data hold"
    ]


def standard_deviations_summary(sigma: dict[str, torch.Tensor] | None) -> str:
    """Standard deviations by the names of :attr:`CameraImuCalibration.standard_deviations` in one line:
    ``T_cam_imu``'s rotation (deg) and translation (mm) as the norms of their three axes', the time
    shift (ms), the line delay (us/row); "not computed" for None."""
    if sigma is None:
        return "not computed"
    line = (
        f"rotation {float(sigma['T_cam_imu_rotation_rad'].norm()) * 180 / math.pi:.3f} deg, "
        f"translation {float(sigma['T_cam_imu_translation_m'].norm()) * 1e3:.2f} mm, "
        f"timeshift {float(sigma['timeshift_cam_imu_s']) * 1e3:.3f} ms"
    )
    if "line_delay_s_per_row" in sigma:
        line += f", line delay {float(sigma['line_delay_s_per_row']) * 1e6:.3f} us/row"
    return line


def rig_imu_standard_deviations(covariance: GlobalCovariance, rig: CameraRig, model: ImuModel) -> dict[str, torch.Tensor]:
    """:attr:`CameraImuCalibration.standard_deviations` (the names and units there) from the globals'
    covariance: ``T_cam_imu``'s and the time shift's (which ``rig`` must estimate), the line delay's where
    it estimates it, and the biases'."""
    extrinsic = covariance.block(rig.cam_imu_tangent)
    rotation, translation = pose_standard_deviations(extrinsic, rig.cam_imu_tangent.detach(), rig.T_cam_imu().detach())
    found = {
        "T_cam_imu_rotation_rad": rotation,
        "T_cam_imu_translation_m": translation,
        "timeshift_cam_imu_s": covariance.standard_deviation(rig.timeshift),
    }
    if rig.line_delay.requires_grad:
        found["line_delay_s_per_row"] = covariance.standard_deviation(rig.line_delay)
    found["gyroscope_bias_rad_s"] = covariance.standard_deviation(model.gyroscope_bias.value)
    found["accelerometer_bias_m_s2"] = covariance.standard_deviation(model.accelerometer_bias.value)
    return found


def _check_finite_corners(observations: TargetObservations) -> None:
    """An InitialisationError for a corner that the mask marks present (or no mask: every corner) whose
    pixel or target point is not finite: the PnP poses skipped it, and the joint solve's cost was NaN."""
    bad = present_but_not_finite(observations.mask, observations.pixels, observations.points_target)
    if bad.numel():
        frame, corner = bad[0].tolist()
        raise InitialisationError(
            f"expected finite pixels and target points wherever observations.mask marks a corner present, got {bad.shape[0]} "
            f"that are not (the first: frame {frame}, corner {corner}): mark missing corners absent in the mask"
        )


def _row_time_check(
    rig: CameraRig, trajectory: SE3Spline, frames: TargetObservations, residual: torch.Tensor, used: torch.Tensor
) -> RowTimeCheck:
    """:class:`RowTimeCheck` of a global-shutter ``rig``'s pixel ``residual`` ``(F, N, 2)`` over the
    corners ``used`` ``(F, N)``; the derivatives by forward differences of the residuals of rigs whose
    line delay or time shift is moved a little (1e-7 s per row: 48 us over 480 rows; 1e-5 s)."""
    steps = {"line_delay": 1e-7, "timeshift": 1e-5}
    columns = []
    for name, step in steps.items():
        moved = CameraRig(
            rig.camera,
            rig.T_cam_imu().detach(),
            timeshift_cam_imu=rig.timeshift.item() + (step if name == "timeshift" else 0.0),
            line_delay=rig.line_delay.item() + (step if name == "line_delay" else 0.0),
        )
        columns.append(((ReprojectionResidual(moved, sigma_px=1.0)(trajectory, frames) - residual) / step)[used].reshape(-1))
    used_residual = residual[used].reshape(-1)
    finite = torch.isfinite(used_residual) & torch.isfinite(columns[0]) & torch.isfinite(columns[1])
    design, y = torch.stack(columns, dim=-1)[finite], used_residual[finite]
    corners = max(int(used.sum()), 1)
    normal, projection = design.mT @ design, design.mT @ y
    if y.numel() < 3 or not bool(normal.diagonal().gt(0).all()):
        return RowTimeCheck(explained_px=0.0, z=0.0)
    # The residual sum of squares that the time shift alone removes, and the two together.
    alone = float(projection[1].square() / normal[1, 1])
    solution = torch.linalg.solve(normal, projection)
    both = float(projection @ solution)
    noise = max(float(y @ y) - both, 0.0) / (y.numel() - 2)
    error = (noise * torch.linalg.inv(normal)[0, 0]).clamp_min(0).sqrt()
    z = float(solution[0] / error) if float(error) > 0 else 0.0
    return RowTimeCheck(explained_px=max(both - alone, 0.0) ** 0.5 / corners**0.5, z=z)
