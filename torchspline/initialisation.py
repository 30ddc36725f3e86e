r"""Initial values of a camera-IMU calibration, computed from the raw data alone.

The joint refinement (:class:`~torchspline.residuals.SplineFusionObjective`) needs a starting point
close enough to converge. This module builds one from the measurements, never from known answers,
in the order Kalibr's ``kalibr_calibrate_imu_camera`` does:

1. :func:`~torchspline.target_poses.target_poses_pnp`: each frame's camera pose ``T_cam_target`` from the target corners (a
   homography or kornia's DLT, then Levenberg-Marquardt on the reprojection error).
2. A spline of ``T_target_cam`` through those poses (:func:`~torchspline.fit.fit_pose_spline`), in camera
   time; the world frame is the target frame. Its ``angular_velocity_body`` is the camera's angular
   velocity in the camera frame.
3. :func:`~torchspline.time_alignment.estimate_time_offset`: a first Kalibr ``timeshift_cam_imu`` (:math:`t_{imu} = t_{cam} + \tau`)
   by cross-correlating :math:`|\omega_{cam}|` with :math:`|\omega_{imu}|`, which do not depend on the
   unknown rotation between the sensors.
4. :func:`~torchspline.time_alignment.refine_offset_and_rotation`: the offset and the rotation ``R_cam_imu`` with
   :math:`\omega_{cam} = R_{cam,imu}\,\omega_{imu}` (:func:`~torchspline.time_alignment.align_rotation`, Kabsch) together.
5. :func:`initial_gravity_and_bias` and :func:`initial_gyroscope_bias`: gravity in the target frame and
   constant biases by linear least squares.

:func:`initialise_camera_imu` runs all five; :func:`initialise_imu_on_trajectory` steps 3 to 5 on a
given trajectory, and :func:`initialise_imus_on_trajectories` the same for many sequences at once.
The translation of ``T_cam_imu`` starts at zero: it is observable only through the accelerometer's
lever-arm terms, which the joint refinement estimates.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ._validation import check_increasing_seconds, check_positive, check_shape
from .camera import CameraModel
from .errors import IllConditionedError, InitialisationError, ShapeError
from .fit import PoseFitReport, fit_pose_spline
from .imu import STANDARD_GRAVITY
from .lie import inverse_se3, mat_t_vec, matvec, pose_from_parts
from .records import TargetObservations, stack_padded
from .spline import SE3Spline, SplitSpline
from .target_poses import target_poses_pnp
from .time_alignment import _between_poses, _camera_at_imu_times, _inside_span, _search_offsets, align_rotation, estimate_time_offset

__all__ = [
    "InitialCalibration",
    "initial_gravity_and_bias",
    "initial_gyroscope_bias",
    "initialise_camera_imu",
    "initialise_imu_on_trajectory",
    "initialise_imus_on_trajectories",
    "InitialImu",
]

# Relative cost decrease at which a starting pose-spline fit stops (Ceres' default function tolerance;
# fit_pose_spline's own default is 1e-10). The joint solve refines every control pose, so the start
# only needs to be close: at 1e-10 the fit to EuRoC V1_01_easy's 28,712 mocap poses ran all 30
# iterations (17.5 s) for decreases of 1e-8 per step, all of them a last control pose that only the
# final 5 ms of poses reach (u^3 / 6 <= 1.7e-4) drifting by 0.37 rad, while the other poses agreed to
# 5e-12 after 3 iterations; the mocap calibration's results stayed the same to 1e-12 there. On EuRoC
# imu_april the camera spline's fit stops after 5 iterations instead of 19 (0.77 -> 0.21 s) and
# T_cam_imu moves by 8e-7 (the joint solve's own stopping level), no printed figure.
START_TOLERANCE = 1e-6

# The half-width of the offsets the IMU initialisation searches around the correlation's (s).
_SEARCH_S = 0.05

# The smallest max_offset_s the IMU initialisation takes (s): the correlation's grid at half of it.
MIN_MAX_OFFSET_S = 1e-3
# The correlation's grid has this many points per step of the spline's samples (_first_offset's `step`,
# at most the IMU's period): a finer grid adds nothing to linearly interpolated samples but work, and
# the search above refines the offset to 1e-5 s. For 200 Hz samples (1 ms against the 0.1 ms of
# estimate_time_offset's default), on the 8 simulated 10 s mocap sequences of benchmarks/batched_fit.py,
# the correlation's offsets moved by at most 8 us and the searched ones by 3.6 us (the search's
# tolerance is 10 us), and their batched mocap._prepare took 0.51-0.52 against 0.66-0.73 s.
_CORRELATION_POINTS_PER_SAMPLE = 5


# --------------------------------------------------------------------------------------------------
# Gravity and biases


def initial_gravity_and_bias(
    rotation_world_imu: torch.Tensor,
    acceleration_world: torch.Tensor,
    accelerometer: torch.Tensor,
    *,
    min_excitation: float = 1e-2,
) -> tuple[torch.Tensor, torch.Tensor, float]:
    r"""Gravity in the world frame and a constant accelerometer bias by linear least squares.

    The accelerometer model of :mod:`torchspline.imu` (without scale and misalignment),
    :math:`f_i = R_i^\top (a_i - g) + b_a`, is linear in :math:`(g, b_a)`:

    .. math:: \begin{bmatrix} -R_i^\top & I \end{bmatrix} \begin{bmatrix} g \\ b_a \end{bmatrix}
              = f_i - R_i^\top a_i

    It separates :math:`g` from :math:`b_a` only if the IMU's attitude varies about two axes at least
    (a rotation about one axis leaves the components along that axis confounded). The singular values of
    the stacked matrix are :math:`\sqrt{M \pm \sigma_j(\sum_i R_i)}`; their smallest-to-largest ratio,
    about half the RMS spread of the attitude in radians about its least-excited axis, below
    ``min_excitation`` raises rather than return an arbitrary split (the simulated recordings of the
    tests, which turn by up to 0.3 to 0.7 rad about each axis, have 0.05 to 0.14).

    Args:
        rotation_world_imu: the IMU's attitude at the accelerometer's sample times, ``(M, 3, 3)``.
        acceleration_world: the IMU's acceleration in the world frame at those times, m/s², ``(M, 3)``.
        accelerometer: the accelerometer readings (specific force), m/s², ``(M, 3)``.
        min_excitation: smallest admitted singular-value ratio; 0 disables the check.

    Returns:
        ``(gravity_world (3,), accelerometer_bias (3,), rms)``: ``rms`` is the root mean square of the
        residual vectors' norms, m/s² (noise plus whatever the model leaves out).

    Raises:
        ShapeError: shapes other than ``(M, 3, 3)``, ``(M, 3)``, ``(M, 3)`` with ``M >= 2``.
        IllConditionedError: the singular-value ratio is below ``min_excitation``.

    Example:
        >>> from torchspline.lie import exp_so3
        >>> rotation = exp_so3(torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0]], dtype=torch.float64))
        >>> g, b_a = torch.tensor([0.0, 0.0, -9.81], dtype=torch.float64), torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
        >>> f = (rotation.mT @ -g) + b_a  # at rest: a = 0
        >>> gravity, bias, rms = initial_gravity_and_bias(rotation, torch.zeros(3, 3, dtype=torch.float64), f)
        >>> torch.allclose(gravity, g), torch.allclose(bias, b_a), rms < 1e-12
        (True, True, True)
    """
    count = check_shape(rotation_world_imu, "rotation_world_imu", ("M", 3, 3), minimum={"M": 2})
    check_shape(acceleration_world, "acceleration_world", ("M", 3), sizes=count)
    check_shape(accelerometer, "accelerometer", ("M", 3), sizes=count)
    if isinstance(min_excitation, bool) or not (isinstance(min_excitation, (int, float)) and 0 <= min_excitation < 1):
        raise InitialisationError(f"min_excitation must be a number in [0, 1), got {min_excitation!r}")
    rotation_t = rotation_world_imu.mT
    identity = torch.eye(3, dtype=rotation_t.dtype, device=rotation_t.device).expand_as(rotation_t)
    design = torch.cat([-rotation_t, identity], dim=-1).flatten(0, 1)  # (3M, 6)
    rhs = (accelerometer.to(rotation_t.dtype) - matvec(rotation_t, acceleration_world.to(rotation_t.dtype))).flatten()
    singular = torch.linalg.svdvals(design)
    if not bool(singular[-1] >= min_excitation * singular[0]):
        raise IllConditionedError(
            "the IMU's attitude must vary about at least two axes to separate gravity from the accelerometer bias: "
            f"expected a singular-value ratio >= {min_excitation}, got {float(singular[-1] / singular[0]):.3g}"
        )
    # driver="gelsd" (SVD): the CPU default, gelsy, gave a different last bit for the same input in 88
    # of 100 calls on this project's VM (torch 2.13.0, MKL), depending on the process's memory, and made
    # repeated calibrations of one recording differ by up to 3e-11; gelsd and gels repeat to the bit.
    driver = "gelsd" if design.device.type == "cpu" else None
    solution = torch.linalg.lstsq(design, rhs.unsqueeze(-1), driver=driver).solution.squeeze(-1)
    residual = (design @ solution - rhs).unflatten(0, (-1, 3))
    return solution[:3], solution[3:], float(residual.square().sum(-1).mean().sqrt())


def initial_gyroscope_bias(angular_velocity_cam: torch.Tensor, gyroscope: torch.Tensor, R_cam_imu: torch.Tensor) -> torch.Tensor:
    r"""The constant gyroscope bias :math:`b_g = \operatorname{mean}_i(\omega_{m,i} - R_{cam,imu}^\top\, \omega_{cam,i})`.

    Args:
        angular_velocity_cam: camera angular velocities in the camera frame at the gyroscope's sample
            times, rad/s, ``(M, 3)``.
        gyroscope: the gyroscope readings, rad/s, ``(M, 3)``.
        R_cam_imu: ``(3, 3)``.

    Returns:
        ``(3,)``, rad/s.

    Raises:
        ShapeError: bad shapes.

    Example:
        >>> w_cam = torch.tensor([[0.1, 0.2, 0.3], [0.0, -0.5, 0.2]], dtype=torch.float64)
        >>> initial_gyroscope_bias(w_cam, w_cam + torch.tensor([0.01, 0.0, -0.02], dtype=torch.float64), torch.eye(3, dtype=torch.float64))
        tensor([ 0.0100,  0.0000, -0.0200], dtype=torch.float64)
    """
    count = check_shape(angular_velocity_cam, "angular_velocity_cam", ("M", 3), minimum={"M": 1})
    check_shape(gyroscope, "gyroscope", ("M", 3), sizes=count)
    check_shape(R_cam_imu, "R_cam_imu", (3, 3))
    return (gyroscope.to(R_cam_imu.dtype) - mat_t_vec(R_cam_imu, angular_velocity_cam.to(R_cam_imu.dtype))).mean(0)


# --------------------------------------------------------------------------------------------------
# All together


@dataclass
class InitialImu:
    """What :func:`initialise_imu_on_trajectory` computed.

    Attributes:
        timeshift_body_imu: seconds, ``t_imu = t_body + timeshift`` (``t_body``: the trajectory's clock).
        R_body_imu: ``(3, 3)``, the IMU's orientation in the body frame.
        gravity_world: m/s², ``(3,)``.
        gyroscope_bias: rad/s, ``(3,)``.
        accelerometer_bias: m/s², ``(3,)``.
        accelerometer_rms: RMS residual of the gravity and bias fit, m/s².
    """

    timeshift_body_imu: float
    R_body_imu: torch.Tensor
    gravity_world: torch.Tensor
    gyroscope_bias: torch.Tensor
    accelerometer_bias: torch.Tensor
    accelerometer_rms: float


def initialise_imu_on_trajectory(
    trajectory: SE3Spline | SplitSpline,
    t_imu_s: torch.Tensor,
    gyroscope: torch.Tensor,
    accelerometer: torch.Tensor,
    *,
    knot_spacing_s: float,
    max_offset_s: float = 0.5,
    t_poses_s: torch.Tensor | None = None,
) -> InitialImu:
    r"""Clock offset, IMU orientation, gravity and biases of an IMU rigidly attached to a known trajectory.

    The trajectory is a body's ``T_world_body`` on its own clock (a camera's from PnP poses, a
    motion-capture body's). Steps: a first clock offset from :math:`|\omega_{body}|` and
    :math:`|\omega_{m}|` (:func:`~torchspline.time_alignment.estimate_time_offset`), offset and rotation together
    (:func:`~torchspline.time_alignment.refine_offset_and_rotation`, searching 50 ms either side), then gravity and the accelerometer
    bias (:func:`initial_gravity_and_bias`) and the gyroscope bias (:func:`initial_gyroscope_bias`) with
    the IMU placed at the body's origin (see :func:`initialise_camera_imu` on the lever arm this leaves
    out). Samples within one knot interval of the spline's ends, where its derivatives are least
    constrained, are left out.

    Args:
        trajectory: ``T_world_body`` in body time.
        t_imu_s: IMU timestamps on the IMU clock, float64 s, ``(M,)``.
        gyroscope: angular velocity readings, rad/s, ``(M, 3)``.
        accelerometer: specific force readings, m/s², ``(M, 3)``.
        knot_spacing_s: the trajectory's knot spacing (s), the margin left at its ends.
        max_offset_s: largest clock offset searched (s).
        t_poses_s: the increasing times of the poses the trajectory was fitted to (body time), ``(F,)``:
            where given, only trajectory times within ``knot_spacing_s`` of one enter any step (the
            correlation's body signal, and the IMU samples at the offset), so that a gap of the poses,
            where no pose holds the spline, is left out. Default: the whole trajectory.

    Returns:
        An :class:`InitialImu`.

    Raises:
        ShapeError: bad shapes or dtypes.
        InitialisationError: the trajectory spans two knot intervals or less, too little overlap of the
            two clocks, or an offset beyond ``max_offset_s``.
        IllConditionedError: motion that does not excite enough rotation axes.
    """
    return initialise_imus_on_trajectories(
        [trajectory],
        [t_imu_s],
        [gyroscope],
        [accelerometer],
        knot_spacing_s=knot_spacing_s,
        max_offset_s=max_offset_s,
        t_poses_s=None if t_poses_s is None else [t_poses_s],
    )[0]


def initialise_imus_on_trajectories(
    trajectories: list[SE3Spline | SplitSpline],
    t_imu_s: list[torch.Tensor],
    gyroscope: list[torch.Tensor],
    accelerometer: list[torch.Tensor],
    *,
    knot_spacing_s: float,
    max_offset_s: float = 0.5,
    batched_trajectory: SE3Spline | SplitSpline | None = None,
    labels: list[str] | None = None,
    t_poses_s: list[torch.Tensor] | None = None,
) -> list[InitialImu]:
    """:func:`initialise_imu_on_trajectory` for ``B`` sequences, with the offset search of all of them
    in lockstep (one angular-velocity lookup per search step instead of one per step and sequence).

    Args:
        trajectories: each sequence's ``T_world_body`` in its body time.
        t_imu_s, gyroscope, accelerometer: each sequence's IMU samples, as for
            :func:`initialise_imu_on_trajectory`.
        knot_spacing_s, max_offset_s: as for :func:`initialise_imu_on_trajectory`.
        batched_trajectory: the same trajectories as one spline of batch ``(B,)`` (e.g. from one
            batched :func:`~torchspline.fit.fit_pose_spline`; its element ``b`` must agree with
            ``trajectories[b]`` wherever sequence ``b`` reads it). Default: the sequences' offsets are
            searched one after another.
        labels: a prefix per sequence for error messages (e.g. ``"sequence 3: "``).
        t_poses_s: each sequence's pose times, as for :func:`initialise_imu_on_trajectory`.

    Returns:
        One :class:`InitialImu` per sequence.

    Raises:
        As :func:`initialise_imu_on_trajectory`, for the first sequence that fails, its message prefixed
        with its label.
    """
    knot_spacing_s = check_positive(knot_spacing_s, "knot_spacing_s", " of seconds", InitialisationError)
    max_offset_s = check_positive(max_offset_s, "max_offset_s", " of seconds", InitialisationError)
    if max_offset_s < MIN_MAX_OFFSET_S:
        raise InitialisationError(
            f"max_offset_s must be at least {MIN_MAX_OFFSET_S} s, got {max_offset_s!r}: the correlation's grid is no finer "
            "(1e-5 s took 3.4 GB for 10 s of data), and the refinement after it finds the offset to 1e-5 s within 50 ms of it"
        )
    labels = labels if labels is not None else [""] * len(trajectories)
    t_poses_s = t_poses_s if t_poses_s is not None else [None] * len(trajectories)
    if not len(trajectories) == len(t_imu_s) == len(gyroscope) == len(accelerometer) == len(labels) == len(t_poses_s):
        raise ShapeError(
            f"expected as many IMU time, gyroscope and accelerometer tensors, labels and pose times as trajectories "
            f"({len(trajectories)}), got {len(t_imu_s)}, {len(gyroscope)}, {len(accelerometer)}, {len(labels)} and {len(t_poses_s)}"
        )
    # Where the poses have a gap, no pose holds the spline, and comparing the IMU with it there is
    # comparing it with a made-up motion: every step below reads the spline only within a knot interval
    # of a pose (at the offset tried).
    support = [None if t is None else (t.to(torch.float64), knot_spacing_s) for t in t_poses_s]

    def labelled(b: int, error: InitialisationError) -> InitialisationError:
        return type(error)(f"{labels[b]}{error}")

    starts, used = [], []
    for b, trajectory in enumerate(trajectories):
        try:
            starts.append(_first_offset(trajectory, t_imu_s[b], gyroscope[b], accelerometer[b], knot_spacing_s, max_offset_s, support[b]))
            used.append(_inside_span(trajectory, t_imu_s[b], starts[-1], knot_spacing_s + _SEARCH_S, support[b]))
        except InitialisationError as error:
            raise labelled(b, error) from None
    if batched_trajectory is None:
        groups = [([b], trajectory) for b, trajectory in enumerate(trajectories)]
    else:
        groups = [(list(range(len(trajectories))), batched_trajectory)]
    offsets = [0.0] * len(trajectories)
    for members, spline in groups:
        # Padding: a sequence's own first used sample (inside its spline at every searched offset).
        times, valid = stack_padded([t_imu_s[b][used[b]] for b in members])
        gyro, _ = stack_padded([gyroscope[b][used[b]].to(torch.float64) for b in members])
        start = torch.tensor([starts[b] for b in members], dtype=torch.float64, device=times.device)
        found, edge = _search_offsets(spline, times, gyro, valid, start, _SEARCH_S, 1e-5)
        for i, b in enumerate(members):
            if bool(edge[i]):
                raise labelled(b, InitialisationError(_far_from_correlation_message(starts[b])))
            offsets[b] = float(found[i])
    out = []
    for b, trajectory in enumerate(trajectories):
        try:
            out.append(_imu_at_offset(trajectory, t_imu_s[b], gyroscope[b], accelerometer[b], offsets[b], knot_spacing_s, support[b]))
        except InitialisationError as error:
            raise labelled(b, error) from None
    return out


def _far_from_correlation_message(start: float) -> str:
    """The search around the correlation's offset ended on its edge: what a caller can do about it
    (the search's width is this module's, not the caller's)."""
    return (
        f"the offset that best aligns the angular velocities lies more than {_SEARCH_S} s from the {start:+.4f} s that "
        "the correlation of their magnitudes gave (the edge of the search around it): the magnitudes correlate poorly, "
        "for example with little rotation or a peak of repeated motion; a max_offset_s that leaves that peak out, "
        "or a recording with more varied rotation, may help"
    )


def _first_offset(
    trajectory: SE3Spline | SplitSpline,
    t_imu_s: torch.Tensor,
    gyroscope: torch.Tensor,
    accelerometer: torch.Tensor,
    knot_spacing_s: float,
    max_offset_s: float,
    support: tuple[torch.Tensor, float] | None = None,
) -> float:
    """The arguments' checks and :func:`~torchspline.time_alignment.estimate_time_offset` of the angular-velocity magnitudes."""
    count = check_increasing_seconds(t_imu_s, "t_imu_s", 3, InitialisationError)
    check_shape(gyroscope, "gyroscope", (count, 3))
    check_shape(accelerometer, "accelerometer", (count, 3))
    start, end = trajectory.time_range
    step = min(knot_spacing_s / 10.0, float((t_imu_s[-1] - t_imu_s[0]) / (count - 1)))
    # The spline's ends are the least constrained: with its first and last knot intervals, the RMS error
    # of the angular velocity was 0.047 rad/s instead of 0.016 (simulation, 0.2 s knots), and the clock
    # offset 1.8 ms off instead of 0.2 ms. They stay out of every fit below.
    inner = (start + knot_spacing_s, end - knot_spacing_s)
    t_grid = torch.arange(*inner, step, dtype=torch.float64, device=t_imu_s.device) if inner[1] > inner[0] else t_imu_s[:0]
    if support is not None:
        # Only where poses hold the spline; estimate_time_offset's resampling leaves the gaps out.
        t_grid = t_grid[_between_poses(t_grid, *support)]
    if t_grid.shape[0] < 3:
        raise InitialisationError(
            f"expected a trajectory over more than two knot intervals ({2 * knot_spacing_s} s), got one over {end - start} s"
        )
    with torch.no_grad():
        w_body_grid = trajectory.evaluate(t_grid, derivatives=1).angular_velocity_body
    # Magnitudes first, which need no rotation. A gyroscope bias b_g changes |w| by about b_g . w / |w|,
    # which follows the motion: in simulated 8 s scenes (|b_g| = 0.027 rad/s) this start was 2 to 20 ms
    # off, and refine_offset_and_rotation brought it within 1.2 ms.
    magnitude = gyroscope.to(w_body_grid.dtype).norm(dim=-1)
    return estimate_time_offset(
        t_grid,
        w_body_grid.norm(dim=-1),
        t_imu_s,
        magnitude,
        max_offset_s=max_offset_s,
        resolution_s=min(step / _CORRELATION_POINTS_PER_SAMPLE, max_offset_s / 2),  # at most half the range, as it requires
    )


def _imu_at_offset(
    trajectory: SE3Spline | SplitSpline,
    t_imu_s: torch.Tensor,
    gyroscope: torch.Tensor,
    accelerometer: torch.Tensor,
    timeshift: float,
    knot_spacing_s: float,
    support: tuple[torch.Tensor, float] | None = None,
) -> InitialImu:
    """The rotation (:func:`~torchspline.time_alignment.align_rotation`), gravity and biases at the searched offset."""
    inside, evaluation = _camera_at_imu_times(trajectory, t_imu_s, timeshift, knot_spacing_s, support)
    gyroscope = gyroscope.to(evaluation.pose.dtype)[inside]
    R_body_imu = align_rotation(evaluation.angular_velocity_body, gyroscope)
    rotation_world_imu = evaluation.pose[..., :3, :3] @ R_body_imu
    gravity, accelerometer_bias, accelerometer_rms = initial_gravity_and_bias(
        rotation_world_imu, evaluation.acceleration_world, accelerometer.to(evaluation.pose.dtype)[inside]
    )
    # At a wrong offset (a lesser correlation peak) the rotation and then gravity come out wrong: on
    # EuRoC imu_april with the IMU clock 2 s off, |g| 6.2 m/s^2 and the rotation 136 deg off; at the
    # right one 10.15. A magnitude 30 % off is no IMU's.
    magnitude = float(gravity.norm())
    if not 0.7 * STANDARD_GRAVITY <= magnitude <= 1.3 * STANDARD_GRAVITY:
        raise InitialisationError(
            f"expected gravity of about {STANDARD_GRAVITY} m/s^2 from the accelerometer at the clock offset found "
            f"({timeshift:+.4f} s), got {magnitude:.2f}: the offset may lie beyond max_offset_s, or the readings "
            "are not in m/s^2"
        )
    return InitialImu(
        timeshift_body_imu=timeshift,
        R_body_imu=R_body_imu,
        gravity_world=gravity,
        gyroscope_bias=initial_gyroscope_bias(evaluation.angular_velocity_body, gyroscope, R_body_imu),
        accelerometer_bias=accelerometer_bias,
        accelerometer_rms=accelerometer_rms,
    )


@dataclass
class InitialCalibration:
    """What :func:`initialise_camera_imu` computed.

    The IMU trajectory of the joint refinement follows from these: at IMU time ``t``,
    ``T_world_imu(t) = camera_spline(t - timeshift_cam_imu) @ T_cam_imu`` with world = target.

    Attributes:
        camera_spline: ``T_target_cam`` (``T_world_cam``) in camera time, fitted to the PnP poses.
        camera_fit: how that fit went (:class:`~torchspline.fit.PoseFitReport`).
        T_cam_imu: ``(4, 4)``; the rotation from :func:`~torchspline.time_alignment.align_rotation`, the translation zero.
        timeshift_cam_imu: seconds, ``t_imu = t_cam + timeshift_cam_imu``.
        gravity_world: in the target frame, m/s², ``(3,)``.
        gyroscope_bias: rad/s, ``(3,)``.
        accelerometer_bias: m/s², ``(3,)``.
        accelerometer_rms: RMS residual of the gravity and bias fit, m/s².
        T_cam_target: per-frame PnP poses, ``(F, 4, 4)`` (NaN where not solved).
        pnp_ok: which frames entered the spline fit, ``(F,)`` bool.
        pnp_rms_px: per-frame RMS reprojection error, px, ``(F,)``.
    """

    camera_spline: SE3Spline | SplitSpline
    camera_fit: PoseFitReport
    T_cam_imu: torch.Tensor
    timeshift_cam_imu: float
    gravity_world: torch.Tensor
    gyroscope_bias: torch.Tensor
    accelerometer_bias: torch.Tensor
    accelerometer_rms: float
    T_cam_target: torch.Tensor
    pnp_ok: torch.Tensor
    pnp_rms_px: torch.Tensor


def initialise_camera_imu(
    observations: TargetObservations,
    camera: CameraModel,
    t_imu_s: torch.Tensor,
    gyroscope: torch.Tensor,
    accelerometer: torch.Tensor,
    *,
    knot_spacing_s: float,
    max_offset_s: float = 0.5,
    min_points: int = 6,
    max_rms_px: float = 2.0,
) -> InitialCalibration:
    r"""An initial camera-IMU calibration from target detections and IMU readings alone.

    Steps (module docstring): PnP poses (:func:`~torchspline.target_poses.target_poses_pnp`), a cubic :class:`~torchspline.SE3Spline`
    of ``T_target_cam`` through the usable ones (:func:`~torchspline.fit.fit_pose_spline`), a first clock
    offset from :math:`|\omega_{cam}|` and :math:`|\omega_{m}|` (:func:`~torchspline.time_alignment.estimate_time_offset`), offset and
    rotation together (:func:`~torchspline.time_alignment.refine_offset_and_rotation`, searching 50 ms either side), then gravity,
    accelerometer bias and gyroscope bias with the IMU placed at the camera's origin. Samples within one
    knot interval of the spline's ends, where its derivatives are least constrained, are left out of
    every fit after the spline's.

    Placing the IMU at the camera's origin ignores the lever-arm acceleration
    :math:`\alpha \times r + \omega \times (\omega \times r)` of the true translation :math:`r`. For
    rotation at angular frequency :math:`\nu`, :math:`\alpha \times r` follows the attitude like a gravity
    tilt of about :math:`\nu^2 |r| / |g|` radians, which the fit cannot tell from one: measured 0.39 and
    0.66 degrees for :math:`|r|` = 3.0 and 5.0 cm at 1.0-1.7 rad/s, 1.5 degrees for 5.4 cm at 1.9-2.9 rad/s
    (noise-free simulations, where everything else came out exact). Estimating :math:`r` in the same
    linear fit was exact on noise-free data but 15 to 60 cm off with 0.5 px pixel noise, so it is left to
    the joint refinement.

    Args:
        observations: target detections, ``t_cam_s`` ``(F,)`` on the camera clock. A global shutter is
            assumed; for a rolling shutter the offset found is that of the detected rows' mean exposure,
            about ``timeshift + line_delay * mean row`` (6 to 16 ms off for 30 µs/row in simulations).
        camera: the camera, intrinsics ``(4,)``.
        t_imu_s: IMU timestamps on the IMU clock, float64 s, ``(M,)``, on the same time base as
            ``observations.t_cam_s`` up to the unknown offset.
        gyroscope: angular velocity readings, rad/s, ``(M, 3)``.
        accelerometer: specific force readings, m/s², ``(M, 3)``.
        knot_spacing_s: knot spacing of the camera spline (s). The offset and the rotation come from its
            angular velocity, which carries the PnP noise: on simulated 20 s recordings with 20 Hz frames
            (global shutter, 0.3 px), 0.4 s (eight frames per knot) gave offsets within 0.1 ms where 0.1 s
            gave up to 11 ms; fast motion needs shorter intervals.
        max_offset_s: largest clock offset searched (s).
        min_points: as in :func:`~torchspline.target_poses.target_poses_pnp`.
        max_rms_px: as in :func:`~torchspline.target_poses.target_poses_pnp`.

    Returns:
        An :class:`InitialCalibration`.

    Raises:
        ShapeError: bad shapes or dtypes.
        InitialisationError: fewer than 4 usable frames, usable frames over two knot intervals or less,
            too little overlap of the two clocks, an offset beyond ``max_offset_s``, or a first offset
            more than 50 ms from the refined one.
        IllConditionedError: motion that does not excite enough rotation axes.
    """
    count = check_increasing_seconds(t_imu_s, "t_imu_s", 3, InitialisationError)
    check_shape(gyroscope, "gyroscope", (count, 3))
    check_shape(accelerometer, "accelerometer", (count, 3))
    knot_spacing_s = check_positive(knot_spacing_s, "knot_spacing_s", " of seconds", InitialisationError)
    cam_target, ok, rms_px = target_poses_pnp(observations, camera, min_points=min_points, max_rms_px=max_rms_px)
    if int(ok.sum()) < 4:
        raise InitialisationError(
            f"expected at least 4 frames with a usable target pose, got {int(ok.sum())} of {ok.shape[0]} "
            f"(per-frame RMS reprojection errors: {rms_px.tolist()[:10]}...)"
        )
    t_cam = observations.t_cam_s[ok]
    camera_spline, camera_fit = fit_pose_spline(t_cam, inverse_se3(cam_target[ok]), knot_spacing_s, tolerance=START_TOLERANCE)
    max_offset_s = check_positive(max_offset_s, "max_offset_s", " of seconds", InitialisationError)
    # Where the target was out of view no pose holds the spline: IMU samples there compared the gyroscope
    # with a made-up rotation (a simulated 20 s recording without frames from 4 to 16 s failed its start,
    # the offset 80 ms off; EuRoC imu_april without 30 s of frames: gravity 6.06 m/s^2). Here the IMU
    # samples near a frame at any offset searched; inside, with t_poses_s, every step reads the spline only
    # between frames at most a knot interval apart (at the offset tried, then at the offset found).
    near = _near_frames(t_imu_s, t_cam, max_offset_s + knot_spacing_s)
    imu_start = initialise_imu_on_trajectory(
        camera_spline,
        t_imu_s[near],
        gyroscope[near],
        accelerometer[near],
        knot_spacing_s=knot_spacing_s,
        max_offset_s=max_offset_s,
        t_poses_s=t_cam,
    )
    timeshift, R_cam_imu = imu_start.timeshift_body_imu, imu_start.R_body_imu
    T_cam_imu = pose_from_parts(R_cam_imu, torch.zeros(3, dtype=R_cam_imu.dtype, device=R_cam_imu.device))
    return InitialCalibration(
        camera_spline=camera_spline,
        camera_fit=camera_fit,
        T_cam_imu=T_cam_imu,
        timeshift_cam_imu=timeshift,
        gravity_world=imu_start.gravity_world,
        gyroscope_bias=imu_start.gyroscope_bias,
        accelerometer_bias=imu_start.accelerometer_bias,
        accelerometer_rms=imu_start.accelerometer_rms,
        T_cam_target=cam_target,
        pnp_ok=ok,
        pnp_rms_px=rms_px,
    )


def _near_frames(t_s: torch.Tensor, t_frames_s: torch.Tensor, within_s: float) -> torch.Tensor:
    """Which times ``t_s`` ``(M,)`` lie within ``within_s`` of one of the increasing ``t_frames_s`` ``(F,)``."""
    right = torch.searchsorted(t_frames_s, t_s).clamp(1, t_frames_s.shape[0] - 1)
    distance = torch.minimum((t_s - t_frames_s[right - 1]).abs(), (t_frames_s[right] - t_s).abs())
    return distance <= within_s
