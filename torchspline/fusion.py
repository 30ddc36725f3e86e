r"""Truth-free starting points of target-free visual-inertial fusion: gravity, attitude and landmarks.

Without a calibration target the world frame is free up to a translation and a yaw about gravity (the
gauge of visual-inertial estimation). These pieces fix it and give the joint refinement
(:class:`~torchspline.residuals.SplineFusionObjective` with an
:class:`~torchspline.residuals.InverseDepthReprojectionResidual`) its starting point:

1. :func:`gravity_in_imu`: gravity in the IMU frame at the start of the recording, from the
   accelerometer averaged over a window, each sample first rotated into the window's first IMU frame
   by the integrated gyroscope. With specific force :math:`f = R_{wi}^\top (a_w - g_w)` the average is

   .. math::

      \bar f_0 = \frac{1}{M}\sum_k R_{0k} f_k = R_{w0}^\top \left(\bar a_w - g_w\right),
      \qquad \bar a_w \approx \frac{v_w(t_M) - v_w(t_0)}{t_M - t_0},

   so :math:`-\bar f_0` is gravity, exactly when the rig is static and otherwise up to the window's mean
   acceleration (for the handheld motion of :func:`~torchspline.sim_tracks.tracks_scenario`, 1-2 m/s²
   over a second: 5-10 degrees, which the joint refinement then removes).
2. :func:`attitude_from_gravity`: the rotation ``R_world_imu`` of a z-up world in which that gravity is
   :math:`(0, 0, -|g|)`, with the yaw of the smallest such rotation (yaw is not observable).
3. :func:`consistent_observations`: a gate against gross tracking outliers before anything is
   estimated: consecutive observations of a track, the earlier one's ray turned by the gyroscope's
   rotation, land within a few pixels of each other (translation between frames moves a point little),
   a wrong match anywhere in the image.
4. :func:`triangulate_tracks`: each track's landmark from its rays, given a trajectory guess and the
   rig, by the midpoint method (the point nearest all rays in the least-squares sense; Hartley and
   Sturm, "Triangulation", CVIU 1997), and its inverse depth along its reference ray as
   :class:`~torchspline.residuals.InverseDepthReprojectionResidual` parametrises it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from typing import NamedTuple

import torch

from ._preintegration import (
    _at_times,
    _hermite,
    _integrals,
    _prefix_products,
    _preintegrate,
    _Queries,
    _queries,
    _rotations,
    _rotations_at,
    _samples,
)
from ._validation import check_positive, check_shape
from .errors import ShapeError, TorchsplineError
from .lie import exp_so3, inverse_se3
from .records import FeatureTracks, ImuMeasurements
from .rig import CameraRig
from .spline import SE3Spline, SplitSpline

__all__ = [
    "FusionInitialisationError",
    "gravity_in_imu",
    "attitude_from_gravity",
    "Triangulation",
    "triangulate_tracks",
    "WindowInitialisation",
    "closed_form_initialisation",
    "RecordingInitialisation",
    "initialise_recording",
    "consistent_observations",
]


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


class Triangulation(NamedTuple):
    """What :func:`triangulate_tracks` returns, one entry per track (landmark of the record).

    Attributes:
        points_world: the landmarks, metres, ``(..., L, 3)``.
        inverse_depth: ``1 / z`` of each landmark in its reference camera frame, 1/m, ``(..., L)``; the
            fallback where not ``valid``.
        parallax_rad: the largest angle between the reference ray and another ray of the track, ``(..., L)``.
        valid: enough parallax and in front of every camera that saw it, bool ``(..., L)``.
    """

    points_world: torch.Tensor
    inverse_depth: torch.Tensor
    parallax_rad: torch.Tensor
    valid: torch.Tensor


def _world_cameras(trajectory: SE3Spline | SplitSpline, rig: CameraRig, t_cam: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    t = rig.exposure_time(t_cam, rows).clamp(*trajectory.time_range)
    world_imu = trajectory.evaluate(t, derivatives=0).pose
    return world_imu @ inverse_se3(rig.T_cam_imu().to(world_imu.dtype))


@torch.no_grad()
def triangulate_tracks(
    trajectory: SE3Spline | SplitSpline,
    rig: CameraRig,
    tracks: FeatureTracks,
    *,
    min_parallax_rad: float = math.radians(1.0),
    min_depth_m: float = 0.1,
    fallback_inverse_depth: float = 0.0,
) -> Triangulation:
    r"""Landmarks of feature tracks by the midpoint method, given a trajectory and the rig.

    Each observation (the reference included) at pixel :math:`p` of the frame at :math:`t_{cam}` is the
    ray from the camera centre :math:`c` along :math:`d = R_{wc}\,\pi^{-1}(p) / |\pi^{-1}(p)|`, the
    camera taken at the row's exposure time (the measured row, as the residual does). The landmark
    minimises the summed squared distances to its rays:

    .. math:: \Big(\sum_o I - d_o d_o^\top\Big) X = \sum_o (I - d_o d_o^\top)\, c_o .

    Observations whose ``mask`` is False are left out (``mask = t_cam_s <= t`` triangulates from the
    first frames only). A track is ``valid`` when its parallax reaches ``min_parallax_rad`` and its
    point is at least ``min_depth_m`` in front of every camera that saw it.

    Args:
        trajectory: ``T_world_imu`` in IMU time (a guess).
        rig: the camera rig (intrinsics, extrinsic, time shift, line delay).
        tracks: unbatched tracks, ``O`` observations of ``L`` landmarks.
        min_parallax_rad: the smallest parallax of a valid track.
        min_depth_m: the smallest depth of a valid track in each camera.
        fallback_inverse_depth: the inverse depth given where not valid (0: at infinity, which the
            residual's homogeneous form keeps finite).

    Returns:
        A :class:`Triangulation`, ``(L, ...)``.

    Raises:
        ShapeError: batched tracks.

    Example:
        >>> from torchspline.sim_tracks import tracks_scenario
        >>> scenario = tracks_scenario(duration_s=1.0, landmarks=100, pixel_noise_px=0.0)
        >>> found = triangulate_tracks(scenario.trajectory, scenario.rig, scenario.observations)
        >>> truth = scenario.landmarks_world[scenario.track_landmark]
        >>> bool(found.valid.any()), bool((found.points_world - truth)[found.valid].abs().max() < 1e-6)
        (True, True)
    """
    if tracks.t_cam_s.ndim != 1:
        raise ShapeError(f"tracks.t_cam_s must have shape (O,) (unbatched tracks), got {tuple(tracks.t_cam_s.shape)}")
    count = tracks.reference_t_cam_s.shape[-1]
    camera = rig.camera
    used = torch.ones_like(tracks.landmark, dtype=torch.bool) if tracks.mask is None else tracks.mask
    landmark = tracks.landmark[used]
    ref_world_cam = _world_cameras(trajectory, rig, tracks.reference_t_cam_s, tracks.reference_pixels[:, 1])  # (L, 4, 4)
    obs_world_cam = _world_cameras(trajectory, rig, tracks.t_cam_s[used], tracks.pixels[used][:, 1])  # (O', 4, 4)

    def rays(world_cam: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
        ray_cam = camera.unproject(pixels).to(world_cam.dtype)
        return torch.nn.functional.normalize((world_cam[:, :3, :3] @ ray_cam.unsqueeze(-1)).squeeze(-1), dim=-1)

    ref_ray, obs_ray = rays(ref_world_cam, tracks.reference_pixels), rays(obs_world_cam, tracks.pixels[used])
    directions = torch.cat([ref_ray, obs_ray])
    centres = torch.cat([ref_world_cam[:, :3, 3], obs_world_cam[:, :3, 3]])
    index = torch.cat([torch.arange(count, device=landmark.device), landmark])
    eye = torch.eye(3, dtype=directions.dtype, device=directions.device)
    projector = eye - directions.unsqueeze(-1) * directions.unsqueeze(-2)  # (R, 3, 3)
    system = torch.zeros(count, 3, 3, dtype=directions.dtype, device=directions.device).index_add_(0, index, projector)
    right = torch.zeros(count, 3, dtype=directions.dtype, device=directions.device).index_add_(
        0, index, (projector @ centres.unsqueeze(-1)).squeeze(-1)
    )

    cosine = (obs_ray * ref_ray[landmark]).sum(-1).clamp(-1.0, 1.0)
    parallax = torch.zeros(count, dtype=directions.dtype, device=directions.device).scatter_reduce(
        0, landmark, torch.arccos(cosine), "amax", include_self=True
    )
    enough = parallax >= min_parallax_rad
    # Tracks without parallax have a singular system: solve a regularised one there and mark them invalid.
    points = torch.linalg.solve(torch.where(enough[:, None, None], system, system + eye), right)

    def depth_in(world_cam: torch.Tensor, which: torch.Tensor) -> torch.Tensor:
        cam_world = inverse_se3(world_cam)
        return (cam_world[:, 2, :3] * points[which]).sum(-1) + cam_world[:, 2, 3]

    ref_depth = depth_in(ref_world_cam, torch.arange(count, device=landmark.device))
    nearest = ref_depth.clone().scatter_reduce(0, landmark, depth_in(obs_world_cam, landmark), "amin", include_self=True)
    valid = enough & (nearest >= min_depth_m)
    inverse_depth = torch.where(valid, 1.0 / torch.where(valid, ref_depth, torch.ones_like(ref_depth)), fallback_inverse_depth)
    return Triangulation(points, inverse_depth, parallax, valid)


class WindowInitialisation(NamedTuple):
    """What :func:`closed_form_initialisation` returns: the window's motion, gravity and landmarks.

    The world is z-up with its origin at the IMU's position at the window's first sample and the yaw of
    :func:`attitude_from_gravity` (the smallest rotation that levels the estimated gravity).

    Attributes:
        t_s: the IMU sample times of the window, float64 s, ``(N,)``.
        T_world_imu: the IMU's poses at ``t_s``, ``(N, 4, 4)``; ``T_world_imu[0]`` has zero translation.
        velocity_world: the IMU's velocities at ``t_s``, m/s, ``(N, 3)``.
        gravity_start: gravity in the IMU frame at ``t_s[0]``, m/s², ``(3,)``, of magnitude
            ``gravity_magnitude`` where one was given.
        unconstrained_gravity_start: the least-squares gravity before its magnitude was imposed, ``(3,)``;
            its norm checks the solution against the known magnitude.
        gyroscope_bias: the gyroscope bias used (given or estimated), rad/s, ``(3,)``.
        accelerometer_bias: the accelerometer bias used (given or estimated), m/s², ``(3,)``.
        track_ids: the tracks used (indices of the record's landmarks), int64 ``(L,)``.
        landmarks_world: their points, metres, ``(L, 3)``.
        residual_rms_rad: RMS of the angle between each used ray and the direction to its landmark, rad.
        observations_used: the number of rays (references included) in the solve.
    """

    t_s: torch.Tensor
    T_world_imu: torch.Tensor
    velocity_world: torch.Tensor
    gravity_start: torch.Tensor
    unconstrained_gravity_start: torch.Tensor
    gyroscope_bias: torch.Tensor
    accelerometer_bias: torch.Tensor
    track_ids: torch.Tensor
    landmarks_world: torch.Tensor
    residual_rms_rad: float
    observations_used: int


def _magnitude_constrained(matrix: torch.Tensor, right: torch.Tensor, magnitude: float) -> torch.Tensor:
    r"""The minimiser of :math:`g^\top S g - 2 g^\top s` on the sphere :math:`|g| = G`.

    Its Lagrange condition is :math:`(S - \lambda I) g = s` with :math:`S - \lambda I \succeq 0` at the
    global minimum (the trust-region subproblem; Moré and Sorensen 1983), so :math:`\lambda` is the root
    below the smallest eigenvalue of the increasing secular function :math:`|g(\lambda)| - G`, found by
    bisection.
    """
    eigenvalues, vectors = torch.linalg.eigh(matrix)
    coefficients = vectors.T @ right
    smallest = float(eigenvalues[0])
    low, high = smallest - float(coefficients.norm()) / magnitude - 1.0, smallest
    for _ in range(200):
        middle = 0.5 * (low + high)
        if middle in (low, high):
            break
        norm = float((coefficients / (eigenvalues - middle)).norm())
        low, high = (middle, high) if norm < magnitude else (low, middle)
    gravity = vectors @ (coefficients / (eigenvalues - low))
    # In the "hard case" (s nearly orthogonal to the smallest eigenvector) the secular root misses the
    # sphere; the rescale puts it back on it.
    return gravity * (magnitude / gravity.norm())


def _window_rays(
    tracks: FeatureTracks, rig: CameraRig, t_first: float, t_last: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The rays exposed in ``[t_first, t_last]`` (IMU clock): the references, then the observations
    ``tracks.mask`` keeps, as ``(pixels (R, 2) float64, track (R,), t_ray (R,) float64 s, source (R,))``,
    ``source`` being each ray's observation index, -1 for a reference."""
    count = tracks.reference_t_cam_s.shape[-1]
    device = tracks.landmark.device
    used = torch.ones_like(tracks.landmark, dtype=torch.bool) if tracks.mask is None else tracks.mask
    pixels = torch.cat([tracks.reference_pixels, tracks.pixels[used]]).to(torch.float64)
    track = torch.cat([torch.arange(count, device=device), tracks.landmark[used]])
    source = torch.cat([torch.full((count,), -1, dtype=torch.int64, device=device), torch.nonzero(used).squeeze(-1)])
    t_ray = rig.exposure_time(torch.cat([tracks.reference_t_cam_s, tracks.t_cam_s[used]]), pixels[:, 1]).detach()
    inside = (t_ray >= t_first) & (t_ray <= t_last)
    return pixels[inside], track[inside], t_ray[inside], source[inside]


def _earliest_rays(track: torch.Tensor, t_ray: torch.Tensor, count: int) -> torch.Tensor:
    """Each track's earliest ray ``(count,)`` (or observation, as :func:`~torchspline.fuse.fuse_tracks`
    anchors tracks): the index into the rays ``track`` ``(R,)`` with the smallest
    ``t_ray`` ``(R,)``, the lowest index among equal times, -1 for a track without rays. By minima, which
    do not depend on the order of the writes: an indexed assignment with repeated indices leaves which
    write wins to the threads (it changed with the thread count, and then the tracks chosen)."""
    earliest = torch.full((count,), math.inf, dtype=t_ray.dtype, device=t_ray.device).scatter_reduce(0, track, t_ray, "amin")
    at_earliest = t_ray == earliest[track]
    index = torch.arange(len(track), device=track.device)
    first = torch.full((count,), len(track), dtype=torch.int64, device=track.device)
    first = first.scatter_reduce(0, track[at_earliest], index[at_earliest], "amin")
    return torch.where(first < len(track), first, torch.full_like(first, -1))


@torch.no_grad()
def closed_form_initialisation(
    imu: ImuMeasurements,
    tracks: FeatureTracks,
    rig: CameraRig,
    *,
    t_start_s: float,
    t_end_s: float,
    gyroscope_bias: torch.Tensor | None = None,
    accelerometer_bias: torch.Tensor | None = None,
    gravity_magnitude: float | None = 9.80665,
    max_tracks: int = 150,
    min_tracks: int = 10,
    min_parallax_rad: float = math.radians(1.0),
    reweighting_steps: int = 2,
    gauss_newton_steps: int = 5,
    estimate_gyroscope_bias: bool = True,
    estimate_accelerometer_bias: bool = True,
    outlier_rounds: int = 2,
    outlier_gate_factor: float = 6.0,
    min_outlier_gate_rad: float = 0.01,
    cauchy_reweighting: bool = False,
    velocity_start: torch.Tensor | None = None,
) -> WindowInitialisation:
    r"""A time window's velocity, gravity, poses and landmarks from the IMU and tracks alone: closed form, then Gauss-Newton.

    The linear visual-inertial structure from motion of Martinelli ("Closed-form solution of
    visual-inertial structure from motion", IJCV 2014) in the form of Kaiser, Martinelli, Fontana and
    Scaramuzza ("Simultaneous state initialization and gyroscope bias calibration in visual inertial aided
    navigation", RA-L 2017). In the IMU frame at the window's first sample :math:`t_0`, the gyroscope gives
    :math:`R_0(t)` and the accelerometer the IMU's position up to the initial velocity :math:`v_0` and
    gravity :math:`g` (both in that frame):

    .. math::

        p(t) = v_0 \tau + \tfrac12 g \tau^2 + \Delta p(t), \qquad
        \Delta p(t) = \int_{t_0}^{t}\!\int_{t_0}^{s} R_0(r)\,(f(r) - b_a)\,dr\,ds, \qquad \tau = t - t_0 .

    An observation of track :math:`l` at pixel :math:`u`, exposed at IMU time :math:`t` (its row's time:
    :meth:`~torchspline.rig.CameraRig.exposure_time`), is the ray from the camera centre
    :math:`c = p(t) + R_0(t)\,t_{ic}` along :math:`d = R_0(t) R_{ic}\,\pi^{-1}(u)` (normalised), and the
    landmark :math:`x_l` lies on it: :math:`d \times (x_l - c) = 0`, or equivalently
    :math:`(I - d d^\top)(x_l - c) = 0`, linear in :math:`(x_l, v_0, g)`. The least-squares solution of all
    rays eliminates each landmark (its 3x3 block, a Schur complement) and solves the 6x6 system of
    :math:`(v_0, g)`; each ray is then reweighted by its inverse squared distance to the landmark (so that
    the residual is an angle) and the system solved again. Where ``gravity_magnitude`` is given, gravity is
    then constrained to that magnitude exactly (a trust-region subproblem on the reduced quadratic in
    :math:`g`) and :math:`v_0` and the landmarks follow.

    The linear solve holds the biases at the given values (zero by default). A few Gauss-Newton steps then
    minimise the angular residuals :math:`(I - d d^\top)\,r / |r|`, :math:`r = x_l - c`, over landmarks,
    :math:`v_0`, :math:`g` and, as Kaiser et al. do for the gyroscope, the biases (their columns of the
    Jacobian by central differences of a re-integration for the gyroscope, in closed form for the
    accelerometer, on which the camera centres depend linearly). The angular residual matters: with pixel noise
    the linear one (even reweighted) pulls the solution towards shorter rays, and over a 2 s window the
    metric scale is weakly observable (handheld motion accelerates smoothly), so that pull cost 10-40 cm;
    and a bias of 5 mrad/s or 0.1 m/s² left uncorrected costs 5-50 cm of position over 2 s on
    :func:`~torchspline.sim_tracks.tracks_scenario`, which estimating the biases brings to 1-6 cm.

    Rays are the observations (references included) whose exposure time lies within the window's IMU
    samples; a track is used with at least two rays and ``min_parallax_rad`` between its first ray and
    another (rays compared in the start frame, so rotation does not count), the ``max_tracks`` with the
    most rays first.

    Args:
        imu: unbatched IMU samples (IMU clock), ``t_s`` ``(M,)`` strictly increasing.
        tracks: unbatched feature tracks (camera clock), ``O`` observations of ``L`` landmarks.
        rig: the known camera rig (intrinsics, ``T_cam_imu``, time shift, line delay).
        t_start_s: the window's start, IMU clock, s.
        t_end_s: the window's end, IMU clock, s.
        gyroscope_bias: subtracted from the gyroscope, rad/s, ``(3,)``; None for zero (the starting
            value where it is estimated).
        accelerometer_bias: subtracted from the accelerometer, m/s², ``(3,)``; None for zero (likewise).
        gravity_magnitude: the known magnitude of gravity, m/s²; None to keep the linear solution.
        max_tracks: the most tracks used.
        min_tracks: the fewest usable tracks accepted.
        min_parallax_rad: the smallest parallax of a usable track.
        reweighting_steps: linear solves after the first with rays weighted by their inverse squared distance.
        gauss_newton_steps: Gauss-Newton steps on the angular residuals after the linear solves (each
            also taken again with gravity's magnitude imposed); 0 for the linear solution alone.
        estimate_gyroscope_bias: estimate the gyroscope bias in the Gauss-Newton steps (from the given one).
        estimate_accelerometer_bias: estimate the accelerometer bias likewise.
        outlier_rounds: at most this many times, rays whose angular residual exceeds
            ``max(min_outlier_gate_rad, outlier_gate_factor × median)`` are removed (a reference ray takes
            its track with it) and the window solved again without them; a wrong match left in the
            linear solve can cost metres.
        outlier_gate_factor: the gate in medians of the rays' angular residuals.
        min_outlier_gate_rad: the smallest gate, rad (0.01 rad is 5 px at EuRoC's focal length).
        cauchy_reweighting: also weight the rays of the linear solves by a Cauchy kernel of their angles
            (scale half that gate). Taken by itself when a solve ends with an RMS angle above
            ``min_outlier_gate_rad`` (a wrong match that the gate cannot single out because it broke the
            whole solve), the plain solve kept where the weighted one is singular; not by default, since
            it cost some windows of clean recordings their accuracy (5 mrad instead of 1.4).
        velocity_start: the IMU's velocity at the window's first sample in its own frame there
            (:math:`v_0`), m/s, ``(3,)``, held at that value (a prior of 10^4 times the system's largest
            diagonal entry) instead of estimated: the metric scale then comes from it, where a rig that
            barely accelerates leaves the window without it (:func:`initialise_recording` passes the
            chain's velocity); None to estimate it.

    Returns:
        A :class:`WindowInitialisation`: ``N`` samples, ``L`` tracks.

    Raises:
        ShapeError: batched records or biases of the wrong shape.
        ValueError: ``t_end_s <= t_start_s``.
        FusionInitialisationError: fewer than 8 IMU samples in the window, fewer than ``min_tracks``
            usable tracks, or a singular system for velocity and gravity.

    Example:
        >>> from torchspline.sim_tracks import tracks_scenario
        >>> scenario = tracks_scenario(duration_s=2.0, seed=1)
        >>> found = closed_form_initialisation(scenario.imu_data, scenario.observations, scenario.rig,
        ...                                    t_start_s=0.3, t_end_s=1.8)
        >>> found.T_world_imu.shape, abs(float(found.unconstrained_gravity_start.norm()) - 9.81) < 0.3
        (torch.Size([301, 4, 4]), True)
    """
    if imu.t_s.ndim != 1 or tracks.t_cam_s.ndim != 1:
        raise ShapeError(f"imu.t_s and tracks.t_cam_s must be unbatched, got {tuple(imu.t_s.shape)} and {tuple(tracks.t_cam_s.shape)}")
    if not t_end_s > t_start_s:
        raise TorchsplineError(f"t_end_s must be after t_start_s, got {t_start_s} and {t_end_s}")
    window = _window_samples(imu, t_start_s, t_end_s, 8)
    f64 = torch.float64
    t, gyroscope, accelerometer = window.t_s, window.gyroscope.to(f64), window.accelerometer.to(f64)
    if velocity_start is not None:
        check_shape(velocity_start, "velocity_start", (3,))
        known_velocity = velocity_start.detach().to(f64)
    bias = torch.zeros(6, dtype=f64, device=t.device)
    for name, value, part in (("gyroscope_bias", gyroscope_bias, slice(0, 3)), ("accelerometer_bias", accelerometer_bias, slice(3, 6))):
        if value is not None:
            check_shape(value, name, (3,))
            bias[part] = value.detach().to(f64)

    # Rays: the references first, then the observations, each at its row's IMU time.
    count = tracks.reference_t_cam_s.shape[-1]
    used = torch.ones_like(tracks.landmark, dtype=torch.bool) if tracks.mask is None else tracks.mask
    pixels, track, t_ray, source = _window_rays(tracks, rig, float(t[0]), float(t[-1]))
    imu_cam = inverse_se3(rig.T_cam_imu().detach().to(f64))
    ray_imu = imu_cam[:3, :3] @ rig.camera.unproject(pixels).detach().to(f64).unsqueeze(-1)  # (R, 3, 1)

    samples, every_ray = _samples(t), _queries(t, t_ray)

    def geometry(bias: torch.Tensor, rays: torch.Tensor, queries: _Queries):
        """Unit rays ``d`` and camera centres ``b = Δp + R_0 t_ic`` (the centre less ``M θ``) in the start
        frame of the rays ``rays`` (their ``queries``), and the integrals at the samples, for the biases
        ``bias`` = (gyroscope, accelerometer)."""
        gyro = gyroscope - bias[:3]
        rotation, delta_p, delta_v = _preintegrate(samples, gyro, accelerometer - bias[3:])
        rotation_ray, delta_p_ray = _at_times(queries, gyro, rotation, delta_p, delta_v)
        direction = torch.nn.functional.normalize((rotation_ray @ ray_imu[rays]).squeeze(-1), dim=-1)
        centre = delta_p_ray + (rotation_ray @ imu_cam[:3, 3].unsqueeze(-1)).squeeze(-1)
        return direction, centre, (rotation, delta_p, delta_v)

    # Usable tracks: enough rays and parallax (rays compared in the start frame), the longest first.
    direction, _, _ = geometry(bias, torch.arange(len(track), device=t.device), every_ray)
    rays = torch.bincount(track, minlength=count)
    first = _earliest_rays(track, t_ray, count)
    cosine = (direction * direction[first.clamp(min=0)[track]]).sum(-1).clamp(-1.0, 1.0)
    parallax = torch.zeros(count, dtype=f64, device=t.device).scatter_reduce(0, track, torch.arccos(cosine), "amax", include_self=True)
    candidates = torch.nonzero((first >= 0) & (rays >= 2) & (parallax >= min_parallax_rad)).squeeze(-1)
    if len(candidates) < min_tracks:
        raise FusionInitialisationError(
            f"expected at least {min_tracks} tracks with 2 or more rays and {min_parallax_rad:.4f} rad of parallax "
            f"in [{t_start_s}, {t_end_s}] s, got {len(candidates)}"
        )
    ranking = torch.argsort(rays[candidates].to(f64) + parallax[candidates] / (2 * math.pi), descending=True, stable=True)
    track_ids = candidates[ranking[:max_tracks]].sort().values
    slot = torch.full((count,), -1, dtype=torch.int64, device=t.device)
    slot[track_ids] = torch.arange(len(track_ids), device=t.device)
    kept = torch.nonzero(slot[track] >= 0).squeeze(-1)
    kept_rays = every_ray.select(kept)
    index, tau = slot[track[kept]], (t_ray[kept] - t[0]).unsqueeze(-1)
    landmarks = len(track_ids)

    # θ = (v0, g, biases estimated); a ray's centre is c = b + M (v0, g) with M = [τ I, τ²/2 I].
    eye = torch.eye(3, dtype=f64, device=t.device)
    design = torch.cat([tau.unsqueeze(-1) * eye, 0.5 * (tau * tau).unsqueeze(-1) * eye], -1)  # (R, 3, 6)
    # The biases estimated (indices into (gyroscope, accelerometer)); θ carries them only after the linear solves.
    estimated = [i for i, flag in enumerate([estimate_gyroscope_bias] * 3 + [estimate_accelerometer_bias] * 3) if flag]
    steps = [1e-4] * 3  # finite-difference steps of the gyroscope bias, rad/s

    def biases_of(theta: torch.Tensor) -> torch.Tensor:
        full = bias.clone()
        if len(theta) > 6:
            full[estimated] = theta[6:]
        return full

    def residuals(points: torch.Tensor, theta: torch.Tensor, weight: torch.Tensor | None, biases: torch.Tensor | None = None):
        """Per ray: the residual ``(R, 3)``, its Jacobian in the landmark ``(R, 3, 3)`` and the offset r = x - c.
        With ``weight`` the linear residual w^½ P r; else the angular one P r / |r|, whose Jacobian is
        P (I - r̂ r̂ᵀ) / |r| and which, unlike the linear one, has no pull towards shorter rays from the
        pixel noise."""
        direction, centre, _ = geometry(biases_of(theta) if biases is None else biases, kept, kept_rays)
        projector = eye - direction.unsqueeze(-1) * direction.unsqueeze(-2)
        offset = points[index] - centre - (design @ theta[:6].unsqueeze(-1)).squeeze(-1)
        if weight is not None:
            jacobian = weight.sqrt()[:, None, None] * projector
            return (jacobian @ offset.unsqueeze(-1)).squeeze(-1), jacobian, offset
        distance = offset.norm(dim=-1, keepdim=True).clamp(min=1e-9)
        unit = offset / distance
        jacobian = projector @ (eye - unit.unsqueeze(-1) * unit.unsqueeze(-2)) / distance.unsqueeze(-1)
        return (projector @ unit.unsqueeze(-1)).squeeze(-1), jacobian, offset

    def step(points: torch.Tensor, theta: torch.Tensor, weight: torch.Tensor | None, magnitude: float | None):
        """One Gauss-Newton step (exact for the linear residual), landmarks eliminated by their 3x3 blocks."""
        residual, jacobian_x, _ = residuals(points, theta, weight)
        columns = [-jacobian_x @ design]
        size = len(theta)
        if size > 6 and max(estimated) >= 3:
            # The accelerometer bias moves the camera centres alone, linearly: Δp less (∬ R) b_a, so
            # the offsets x - c by (∬ R) b_a. Its columns in closed form; the gyroscope's turn the rays too.
            rotation_integral, slope = _integrals(samples, _rotations(samples, gyroscope - biases_of(theta)[:3]).flatten(-2))
            offset_by_bias = _hermite(kept_rays, rotation_integral, slope).unflatten(-1, (3, 3))  # (R, 3, 3)
        for which in estimated if size > 6 else []:
            if which >= 3:
                columns.append(jacobian_x @ offset_by_bias[..., which - 3 : which - 2])
                continue
            shift = torch.zeros_like(bias)
            shift[which] = steps[which]
            biases = biases_of(theta)
            plus = residuals(points, theta, weight, biases + shift)[0]
            minus = residuals(points, theta, weight, biases - shift)[0]
            columns.append(((plus - minus) / (2 * steps[which])).unsqueeze(-1))
        jacobian_theta = torch.cat(columns, -1)  # (R, 3, size)
        jx_t = jacobian_x.transpose(-1, -2)
        block = torch.zeros(landmarks, 3, 3, dtype=f64, device=t.device).index_add_(0, index, jx_t @ jacobian_x)
        # Depth along a ray is constrained by parallax alone: a whisker of damping keeps the block regular.
        block = block + 1e-9 * block.diagonal(dim1=-2, dim2=-1).sum(-1)[:, None, None] * eye
        coupling = torch.zeros(landmarks, 3, size, dtype=f64, device=t.device).index_add_(0, index, jx_t @ jacobian_theta)
        right_x = -torch.zeros(landmarks, 3, dtype=f64, device=t.device).index_add_(0, index, (jx_t @ residual.unsqueeze(-1)).squeeze(-1))
        jt_t = jacobian_theta.transpose(-1, -2)
        normal = (jt_t @ jacobian_theta).sum(0)
        right_theta = -(jt_t @ residual.unsqueeze(-1)).squeeze(-1).sum(0)
        block_inverse = torch.linalg.inv(block)
        coupling_t = coupling.transpose(-1, -2)
        reduced = normal - (coupling_t @ block_inverse @ coupling).sum(0)
        reduced_right = right_theta - (coupling_t @ block_inverse @ right_x.unsqueeze(-1)).squeeze(-1).sum(0)
        if velocity_start is not None:  # v0 held: a stiff prior on θ's first three entries
            stiffness = 1e4 * float(reduced.diagonal().max())
            reduced = reduced + torch.diag(torch.tensor([stiffness] * 3 + [0.0] * (size - 3), dtype=f64, device=t.device))
            reduced_right = reduced_right.clone()
            reduced_right[:3] += stiffness * (known_velocity - theta[:3])
        eigenvalues = torch.linalg.eigvalsh(reduced)
        if not bool(eigenvalues[0] > 1e-12 * eigenvalues[-1]):
            raise FusionInitialisationError(f"the system for velocity, gravity and biases is singular (eigenvalues {eigenvalues.tolist()})")
        if magnitude is None:
            theta_step = torch.linalg.solve(reduced, reduced_right)
        else:
            # The step's quadratic in absolute θ, minimised with the other unknowns free and |g| = magnitude.
            absolute_right = reduced_right + reduced @ theta
            g, o = torch.tensor([3, 4, 5], device=t.device), torch.tensor([i for i in range(size) if i not in (3, 4, 5)], device=t.device)
            s_oo, s_og, s_gg = reduced[o][:, o], reduced[o][:, g], reduced[g][:, g]
            gravity_matrix = s_gg - s_og.T @ torch.linalg.solve(s_oo, s_og)
            gravity_right = absolute_right[g] - s_og.T @ torch.linalg.solve(s_oo, absolute_right[o])
            gravity = _magnitude_constrained(gravity_matrix, gravity_right, magnitude)
            new = torch.empty_like(theta)
            new[g], new[o] = gravity, torch.linalg.solve(s_oo, absolute_right[o] - s_og @ gravity)
            theta_step = new - theta
        points_step = (block_inverse @ (right_x - coupling @ theta_step).unsqueeze(-1)).squeeze(-1)
        return points + points_step, theta + theta_step

    # The linear solve with the given biases, reweighted, then Gauss-Newton on the angular residuals.
    linear = torch.ones(len(kept), dtype=f64, device=t.device)
    points, theta = torch.zeros(landmarks, 3, dtype=f64, device=t.device), torch.zeros(6, dtype=f64, device=t.device)
    for _ in range(reweighting_steps + 1):
        points, theta = step(points, theta, linear, None)
        weighted, _, offset = residuals(points, theta, linear)
        distance = offset.norm(dim=-1).clamp(min=0.1)
        weights = distance.pow(-2)
        if cauchy_reweighting:
            # Cauchy weights of the rays' angles keep a wrong match from pulling its landmark onto a camera
            # centre, where the inverse squared distance would then let it dominate the solve.
            angle = (weighted / linear.sqrt().unsqueeze(-1)).norm(dim=-1) / distance
            weights = weights / (1 + (angle / (0.5 * min_outlier_gate_rad)).square())
        linear = weights / weights.mean()
    if gauss_newton_steps > 0:
        theta = torch.cat([theta, bias[estimated]])
    # A Gauss-Newton step whose system turns singular (the solve has wandered off, e.g. on a model that
    # does not fit the data) ends the iterations at the last regular estimate.
    with contextlib.suppress(FusionInitialisationError):
        for _ in range(gauss_newton_steps):
            points, theta = step(points, theta, None, None)
    unconstrained_gravity = theta[3:6].clone()
    if gravity_magnitude is not None:
        with contextlib.suppress(FusionInitialisationError):
            for _ in range(max(1, gauss_newton_steps)):
                points, theta = step(points, theta, None if gauss_newton_steps else linear, float(gravity_magnitude))
    velocity0, gravity, final_bias = theta[:3], theta[3:6], biases_of(theta)
    residual = residuals(points, theta, None)[0]
    angle = residual.norm(dim=-1)
    residual_rms = float(angle.pow(2).mean().sqrt())
    options = dict(
        t_start_s=t_start_s, t_end_s=t_end_s, gyroscope_bias=gyroscope_bias, accelerometer_bias=accelerometer_bias,
        gravity_magnitude=gravity_magnitude, max_tracks=max_tracks, min_tracks=min_tracks, min_parallax_rad=min_parallax_rad,
        reweighting_steps=reweighting_steps, gauss_newton_steps=gauss_newton_steps, estimate_gyroscope_bias=estimate_gyroscope_bias,
        estimate_accelerometer_bias=estimate_accelerometer_bias, outlier_rounds=outlier_rounds, outlier_gate_factor=outlier_gate_factor,
        min_outlier_gate_rad=min_outlier_gate_rad, cauchy_reweighting=cauchy_reweighting, velocity_start=velocity_start,
    )  # fmt: skip
    outlying = angle > max(min_outlier_gate_rad, outlier_gate_factor * float(angle.median()))
    if outlier_rounds > 0 and bool(outlying.any()):
        ray_source, ray_track = source[kept][outlying], track[kept][outlying]
        mask = used.clone()
        mask[ray_source[ray_source >= 0]] = False
        mask &= ~torch.isin(tracks.landmark, ray_track[ray_source < 0])  # a bad reference: the whole track
        screened = dataclasses.replace(tracks, mask=mask)
        return closed_form_initialisation(imu, screened, rig, **{**options, "outlier_rounds": outlier_rounds - 1})
    if residual_rms > min_outlier_gate_rad and not cauchy_reweighting:
        try:
            return closed_form_initialisation(imu, tracks, rig, **{**options, "cauchy_reweighting": True})
        except FusionInitialisationError:  # the weights left too little: keep the plain solve
            pass

    _, _, (rotation, delta_p, delta_v) = geometry(final_bias, kept[:0], kept_rays.select(kept[:0]))
    world_start = attitude_from_gravity(gravity)
    T_world_imu, velocity_world = _window_motion(t, (rotation, delta_p, delta_v), velocity0, gravity, world_start)
    return WindowInitialisation(
        t_s=t,
        T_world_imu=T_world_imu,
        velocity_world=velocity_world,
        gravity_start=gravity,
        unconstrained_gravity_start=unconstrained_gravity,
        gyroscope_bias=final_bias[:3],
        accelerometer_bias=final_bias[3:],
        track_ids=track_ids,
        landmarks_world=points @ world_start.T,
        residual_rms_rad=residual_rms,
        observations_used=len(kept),
    )


def _window_motion(
    t: torch.Tensor,
    integrals: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    velocity_start: torch.Tensor,
    gravity_start: torch.Tensor,
    world_start: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""``(T_world_imu (N, 4, 4), velocity_world (N, 3))`` of a window's samples ``t`` ``(N,)`` from the
    preintegrated ``integrals`` = (``R_0k``, ``Δp_k``, ``Δv_k``), the velocity and gravity in the IMU frame
    at the first sample ``(3,)`` and ``world_start`` = ``R_world_imu`` there ``(3, 3)``:
    :math:`p = v_0 \tau + g \tau^2 / 2 + \Delta p`, :math:`v = v_0 + g \tau + \Delta v` in that frame,
    the origin at the first sample."""
    rotation, delta_p, delta_v = integrals
    elapsed = (t - t[0]).unsqueeze(-1)
    position = velocity_start * elapsed + 0.5 * gravity_start * elapsed**2 + delta_p
    velocity = velocity_start + gravity_start * elapsed + delta_v
    T_world_imu = torch.eye(4, dtype=rotation.dtype, device=t.device).repeat(len(t), 1, 1)
    T_world_imu[:, :3, :3] = world_start @ rotation
    T_world_imu[:, :3, 3] = position @ world_start.T
    return T_world_imu, velocity @ world_start.T


class RecordingInitialisation(NamedTuple):
    """What :func:`initialise_recording` returns.

    Attributes:
        trajectory: ``T_world_imu`` in IMU time over the windows, an :class:`~torchspline.SE3Spline`;
            the world is the first window's (z-up, origin at its first IMU position).
        gravity_world: ``(0, 0, -|g|)``, m/s², ``(3,)``.
        gyroscope_bias: rad/s, ``(3,)``, the median of the estimates of the windows ``"solved"``
            (of every window that could be solved, where none passed the checks).
        accelerometer_bias: m/s², ``(3,)``, likewise.
        windows: each window's :class:`WindowInitialisation`, in its own world.
        status: how each window was solved: ``"solved"`` (biases estimated), ``"biases held"`` (solved
            again with the biases held at the median of the solved windows, its own estimate having
            failed the checks of :func:`initialise_recording`), ``"velocity held"`` (no usable solve
            with the biases held, or one that disagrees with the chain where they overlap: solved again
            with the chain's velocity at its start held too), ``"propagated"`` (where that fails as
            well: the IMU integrated from the chain's attitude and velocity at the window's start, with
            the median biases, no landmarks) or ``"held still"`` (the rays agree with a rig at rest, or
            no usable solve in the first window: the gyroscope's rotation with the position held, zero
            velocity, no landmarks).
    """

    trajectory: SE3Spline
    gravity_world: torch.Tensor
    gyroscope_bias: torch.Tensor
    accelerometer_bias: torch.Tensor
    windows: list[WindowInitialisation]
    status: list[str]


def initialise_recording(
    imu: ImuMeasurements,
    tracks: FeatureTracks,
    rig: CameraRig,
    *,
    window_s: float = 2.0,
    step_s: float = 1.5,
    start_s: float | None = None,
    end_s: float | None = None,
    knot_spacing_s: float = 0.1,
    gravity_magnitude: float = 9.80665,
    max_residual_rad: float = 0.01,
    bias_gate: float = 6.0,
    max_overlap_m: float = 0.05,
) -> RecordingInitialisation:
    """A truth-free starting trajectory of a whole recording from overlapping closed-form windows.

    Windows of ``window_s`` start every ``step_s`` (so consecutive ones overlap), and one more ends at
    ``end_s`` where the regular ones stop short of it; each is solved by
    :func:`closed_form_initialisation` in its own gravity-aligned world, then chained: window ``k + 1``
    is moved by the rigid motion that puts its first pose on the chain's pose at that time, and replaces
    the chain from there on. A cumulative spline is fitted to the chained IMU-rate poses
    (:func:`~torchspline.fit.fit_pose_spline`). Errors add up from window to window (each adds its
    position error at the joint, measured 1-6 cm per 2 s window with 0.5 px noise); the joint
    refinement is left to the solver.

    A window's solve is checked before it joins the chain, since one bad window moves everything after
    it: its RMS ray angle must be at most ``max_residual_rad``, and its biases within
    ``bias_gate`` robust deviations (1.4826 times the median absolute deviation, at least 2 mrad/s and
    0.05 m/s²) of the median over the solved windows, the biases being about constant over a recording
    (where at least 5 windows were solved).
    A window that fails (or whose solve raised :class:`FusionInitialisationError`) is taken as held
    still (the gyroscope's rotation less the median bias, the position held, zero velocity) where its
    rays agree: each track's rays, turned into the window's first IMU frame by that rotation, within
    ``max_residual_rad`` RMS of their mean direction. Otherwise it is solved again with the biases held
    at the median; that solve is kept where its positions agree with the chain's over the windows'
    overlap to ``max_overlap_m``. Otherwise (or where it fails) it is solved again with the chain's
    velocity at its start held as well (:func:`closed_form_initialisation`'s ``velocity_start``), kept on
    the same two checks, and where that fails too the window is propagated: the IMU, less the median
    biases, integrated from the chain's attitude and velocity at the window's start (a first window,
    with no chain to start from, is held still). That is what such windows are on real
    recordings: a rig at rest has no parallax, and the closed form's biases then wander (EuRoC's
    imu_april ends with 7 s at rest, where they reached 800 m/s²; with the biases held its solves
    there were 0.1-0.2 m off), a rig slowing down has too little of it for the scale (there, at 65 s,
    a held-bias solve put the chain 10 cm off the previous window within their 0.5 s of overlap, where
    the solved windows agree to 1-18 mm; with the chain's velocity held, 6 mm), or the view is lost for
    a moment; the joint refinement then moves the positions.

    Args:
        imu: unbatched IMU samples.
        tracks: unbatched feature tracks.
        rig: the camera rig (its calibration as given).
        window_s: window length, s (2 s: 1.5 s windows were marginal for the accelerometer bias).
        step_s: window start spacing, s, at most ``window_s``.
        start_s: the first window's start (default: 0.3 s after the first IMU sample).
        end_s: the last window ends at or before this (default: 0.05 s before the last IMU sample).
        knot_spacing_s: the spline's knot spacing, s.
        gravity_magnitude: m/s².
        max_residual_rad: the largest RMS ray angle of a usable window, rad (0.01 rad is 5 px at
            EuRoC's focal length; clean windows end at 0.5-1.5 mrad).
        bias_gate: how many robust deviations from the windows' median a usable window's biases may be.
        max_overlap_m: the largest distance, m, between a held-bias solve's positions and the chain's
            over their overlap (after the rigid motion that joins them) at which it is kept.

    Returns:
        A :class:`RecordingInitialisation`.

    Raises:
        TorchsplineError: ``step_s`` not in ``(0, window_s]`` or no window fits in the recording.
        FusionInitialisationError: no window of the recording can be solved.
    """
    from .fit import fit_pose_spline

    if not 0 < step_s <= window_s:
        raise TorchsplineError(f"step_s must be in (0, window_s = {window_s}], got {step_s}")
    first = float(imu.t_s[0]) + 0.3 if start_s is None else float(start_s)
    last = float(imu.t_s[-1]) - 0.05 if end_s is None else float(end_s)
    count = math.floor((last - first - window_s) / step_s + 1e-9) + 1
    if count < 1:
        raise TorchsplineError(f"no {window_s} s window fits between {first} s and {last} s")
    starts = [first + k * step_s for k in range(count)]
    if last - (starts[-1] + window_s) > 0.1 * step_s:  # one more window, ending at the end, so the tail is covered
        starts.append(last - window_s)
    solves: list[WindowInitialisation | None] = []
    for window_start in starts:
        try:
            solves.append(
                closed_form_initialisation(
                    imu, tracks, rig, t_start_s=window_start, t_end_s=window_start + window_s, gravity_magnitude=gravity_magnitude
                )
            )
        except FusionInitialisationError:
            solves.append(None)
    solved = [w for w in solves if w is not None]
    if not solved:
        raise FusionInitialisationError(f"none of the {len(starts)} windows of {window_s} s could be solved")
    biases = torch.stack([torch.cat([w.gyroscope_bias, w.accelerometer_bias]) for w in solved])  # (W, 6)
    median = biases.median(0).values
    spread = 1.4826 * (biases - median).abs().median(0).values
    floor = torch.tensor([2e-3] * 3 + [0.05] * 3, dtype=median.dtype, device=median.device)
    gate = bias_gate * torch.maximum(spread, floor)

    def usable(window: WindowInitialisation | None) -> bool:
        if window is None or not window.residual_rms_rad <= max_residual_rad:
            return False
        if len(solved) < 5:  # too few windows for their median and spread to say much
            return True
        deviation = torch.cat([window.gyroscope_bias, window.accelerometer_bias]) - median
        return bool((deviation.abs() <= gate).all())

    windows, status = [], []
    chain: _Chain | None = None
    for window_start, window in zip(starts, solves):
        window_end = window_start + window_s
        state = "solved"
        if not usable(window):
            state, window = _fallback(imu, tracks, rig, window_start, window_end, median, gravity_magnitude, max_residual_rad)
            if chain is not None and (window is None or (state == "biases held" and chain.overlap_m(window) > max_overlap_m)):
                state, window = _continued(
                    imu, tracks, rig, chain, window_start, window_end, median, gravity_magnitude,
                    max_residual_rad=max_residual_rad, max_overlap_m=max_overlap_m,
                )  # fmt: skip
            elif window is None:
                state, window = "held still", _held_still(imu, window_start, window_end, median, gravity_magnitude)
        windows.append(window)
        status.append(state)
        chain = _Chain.start(window, gravity_magnitude) if chain is None else chain.joined(window)
    times, poses = chain.t_s, chain.T_world_imu
    trajectory, _ = fit_pose_spline(times, poses, knot_spacing_s, t0=float(times[0]))
    dtype = poses.dtype
    estimated = [torch.cat([w.gyroscope_bias, w.accelerometer_bias]) for w, state in zip(windows, status) if state == "solved"]
    final = torch.stack(estimated).median(0).values if estimated else median
    return RecordingInitialisation(
        trajectory=trajectory,
        gravity_world=torch.tensor([0.0, 0.0, -gravity_magnitude], dtype=dtype, device=poses.device),
        gyroscope_bias=final[:3],
        accelerometer_bias=final[3:],
        windows=windows,
        status=status,
    )


def _fallback(
    imu: ImuMeasurements,
    tracks: FeatureTracks,
    rig: CameraRig,
    t_start_s: float,
    t_end_s: float,
    biases: torch.Tensor,
    gravity_magnitude: float,
    max_residual_rad: float,
) -> tuple[str, WindowInitialisation | None]:
    """A window whose own solve failed (:func:`initialise_recording`): held still where its rays agree
    with a rig at rest, else solved with ``biases`` ``(6,)`` held; ``(status, window)``, the window None
    where that solve fails too."""
    if _still_rms_rad(imu, tracks, rig, t_start_s, t_end_s, biases) <= max_residual_rad:
        return "held still", _held_still(imu, t_start_s, t_end_s, biases, gravity_magnitude)
    try:
        window = closed_form_initialisation(
            imu, tracks, rig, t_start_s=t_start_s, t_end_s=t_end_s, gravity_magnitude=gravity_magnitude,
            gyroscope_bias=biases[:3], accelerometer_bias=biases[3:], estimate_gyroscope_bias=False, estimate_accelerometer_bias=False,
        )  # fmt: skip
    except FusionInitialisationError:
        window = None
    if window is not None and window.residual_rms_rad <= max_residual_rad:
        return "biases held", window
    return "", None


def _continued(
    imu: ImuMeasurements,
    tracks: FeatureTracks,
    rig: CameraRig,
    chain: _Chain,
    t_start_s: float,
    t_end_s: float,
    biases: torch.Tensor,
    gravity_magnitude: float,
    *,
    max_residual_rad: float,
    max_overlap_m: float,
) -> tuple[str, WindowInitialisation]:
    """A window that neither its own solve nor one with ``biases`` ``(6,)`` held can join the ``chain``
    with (:func:`initialise_recording`): solved with the chain's velocity at its start held too, kept
    within ``max_residual_rad`` RMS ray angle and ``max_overlap_m`` from the chain over the overlap,
    else the IMU integrated from the chain's state; ``(status, window)``."""
    rotation, velocity = chain.state_at(t_start_s)
    with contextlib.suppress(FusionInitialisationError):
        held = closed_form_initialisation(
            imu, tracks, rig, t_start_s=t_start_s, t_end_s=t_end_s, gravity_magnitude=gravity_magnitude,
            gyroscope_bias=biases[:3], accelerometer_bias=biases[3:], estimate_gyroscope_bias=False,
            estimate_accelerometer_bias=False, velocity_start=rotation.mT @ velocity,
        )  # fmt: skip
        if held.residual_rms_rad <= max_residual_rad and chain.overlap_m(held) <= max_overlap_m:
            return "velocity held", held
    return "propagated", _propagated(imu, t_start_s, t_end_s, biases, rotation, velocity, gravity_magnitude)


class _Chain(NamedTuple):
    """The windows chained so far (:func:`initialise_recording`): IMU times ``t_s`` ``(N,)``, poses
    ``T_world_imu`` ``(N, 4, 4)`` and velocities ``velocity_world`` ``(N, 3)`` in the first window's world,
    and gravity there as the last window has it, ``gravity_world`` ``(3,)``: every window's world is
    z-up, but the rigid motions that join them carry each window's attitude error at its start, so
    the chain's own z axis drifts from the vertical (a propagated window that took it for the vertical
    on imu_april's 43rd window gained 0.9 m/s in 2 s)."""

    t_s: torch.Tensor
    T_world_imu: torch.Tensor
    velocity_world: torch.Tensor
    gravity_world: torch.Tensor

    @staticmethod
    def start(window: WindowInitialisation, gravity_magnitude: float) -> _Chain:
        gravity = torch.tensor([0.0, 0.0, -gravity_magnitude], dtype=window.T_world_imu.dtype, device=window.t_s.device)
        return _Chain(window.t_s, window.T_world_imu, window.velocity_world, gravity)

    def _move(self, window: WindowInitialisation) -> torch.Tensor:
        """The rigid motion ``(4, 4)`` that puts the window's first pose on the chain's pose at that time."""
        join = int(torch.searchsorted(self.t_s, window.t_s[0]).clamp(max=len(self.t_s) - 1))
        return self.T_world_imu[join] @ inverse_se3(window.T_world_imu[0])

    def joined(self, window: WindowInitialisation) -> _Chain:
        """The chain with ``window``, moved onto it, replacing it from the window's first time on."""
        move = self._move(window)
        velocity = (move[:3, :3] @ window.velocity_world.unsqueeze(-1)).squeeze(-1)
        keep = self.t_s < window.t_s[0]
        return _Chain(
            torch.cat([self.t_s[keep], window.t_s]),
            torch.cat([self.T_world_imu[keep], move @ window.T_world_imu]),
            torch.cat([self.velocity_world[keep], velocity]),
            move[:3, 2] * -self.gravity_world.norm(),  # the window's gravity (0, 0, -|g|), moved
        )

    def overlap_m(self, window: WindowInitialisation) -> float:
        """The largest distance, m, between the window's positions (moved onto the chain) and the
        chain's at the same times, over their overlap; 0 where they do not overlap."""
        move = self._move(window)
        index = torch.searchsorted(self.t_s, window.t_s).clamp(max=len(self.t_s) - 1)
        shared = self.t_s[index] == window.t_s
        if not bool(shared.any()):
            return 0.0
        moved = (move @ window.T_world_imu[shared])[:, :3, 3]
        return float((moved - self.T_world_imu[index[shared], :3, 3]).norm(dim=-1).max())

    def state_at(self, t_s: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The attitude ``R_world_imu`` ``(3, 3)`` and velocity ``(3,)`` (m/s) of the chain's last sample
        at or before ``t_s``, in a z-up world (the chain's turned so that its gravity points down)."""
        at = torch.tensor(t_s, dtype=self.t_s.dtype, device=self.t_s.device)
        index = int((torch.searchsorted(self.t_s, at, right=True) - 1).clamp(min=0))
        level = attitude_from_gravity(self.gravity_world)
        return level @ self.T_world_imu[index, :3, :3], level @ self.velocity_world[index]


def _propagated(
    imu: ImuMeasurements,
    t_start_s: float,
    t_end_s: float,
    biases: torch.Tensor,
    rotation_world_start: torch.Tensor,
    velocity_world_start: torch.Tensor,
    gravity_magnitude: float,
) -> WindowInitialisation:
    """A window integrated from the IMU alone (:func:`initialise_recording`): the gyroscope and
    accelerometer less ``biases`` ``(6,)`` from the attitude ``rotation_world_start`` ``(3, 3)`` and the
    velocity ``velocity_world_start`` ``(3,)`` (m/s) at the window's start, in a z-up world with
    gravity ``(0, 0, -gravity_magnitude)`` and its origin at the first sample: ``R_k = R_0 R_0k``,
    ``v_k = v_0 + g t_k + R_0 Δv_k``, ``p_k = v_0 t_k + g t_k² / 2 + R_0 Δp_k`` with ``t_k`` from the
    first sample. No landmarks."""
    window = _window_samples(imu, t_start_s, t_end_s, 4)
    f64 = torch.float64
    t = window.t_s
    gyroscope, accelerometer = window.gyroscope.to(f64) - biases[:3], window.accelerometer.to(f64) - biases[3:]
    integrals = _preintegrate(_samples(t), gyroscope, accelerometer)
    start = rotation_world_start.to(f64)
    gravity_start = start.mT @ torch.tensor([0.0, 0.0, -gravity_magnitude], dtype=f64, device=t.device)
    T_world_imu, velocity = _window_motion(t, integrals, start.mT @ velocity_world_start.to(f64), gravity_start, start)
    return _without_landmarks(t, T_world_imu, velocity, gravity_start, biases)


def _without_landmarks(
    t: torch.Tensor, T_world_imu: torch.Tensor, velocity_world: torch.Tensor, gravity_start: torch.Tensor, biases: torch.Tensor
) -> WindowInitialisation:
    """A :class:`WindowInitialisation` of the IMU alone (:func:`_propagated`, :func:`_held_still`): no
    tracks, no residual, ``biases`` ``(6,)`` as given."""
    return WindowInitialisation(
        t_s=t,
        T_world_imu=T_world_imu,
        velocity_world=velocity_world,
        gravity_start=gravity_start,
        unconstrained_gravity_start=gravity_start,
        gyroscope_bias=biases[:3].clone(),
        accelerometer_bias=biases[3:].clone(),
        track_ids=torch.zeros(0, dtype=torch.int64, device=t.device),
        landmarks_world=torch.zeros(0, 3, dtype=T_world_imu.dtype, device=t.device),
        residual_rms_rad=math.nan,
        observations_used=0,
    )


def _still_rms_rad(
    imu: ImuMeasurements, tracks: FeatureTracks, rig: CameraRig, t_start_s: float, t_end_s: float, biases: torch.Tensor
) -> float:
    """How far a window's rays are from a rig at rest: the RMS angle (rad) between each ray (references
    and the observations ``tracks.mask`` keeps, exposed in the window), turned into the window's first
    IMU frame by the gyroscope less ``biases[:3]``, and its track's mean direction, over tracks with at
    least two rays; ``inf`` where there are none. The camera's lever arm is left out (millimetres)."""
    window = imu.between(t_start_s, t_end_s)
    if len(window.t_s) < 8:
        return math.inf
    f64 = torch.float64
    t, gyroscope = window.t_s, window.gyroscope.to(f64) - biases[:3]
    count = tracks.reference_t_cam_s.shape[-1]
    pixels, track, t_ray, _ = _window_rays(tracks, rig, float(t[0]), float(t[-1]))
    rays = torch.bincount(track, minlength=count)
    kept = rays[track] >= 2
    if not bool(kept.any()):
        return math.inf
    rotation_ray = _rotations_at(_queries(t, t_ray[kept]), gyroscope, _rotations(_samples(t), gyroscope))
    imu_cam = inverse_se3(rig.T_cam_imu().detach().to(f64))
    direction = (rotation_ray @ imu_cam[:3, :3] @ rig.camera.unproject(pixels[kept]).detach().to(f64).unsqueeze(-1)).squeeze(-1)
    direction = torch.nn.functional.normalize(direction, dim=-1)
    mean = torch.zeros(count, 3, dtype=f64, device=t.device).index_add_(0, track[kept], direction)
    mean = torch.nn.functional.normalize(mean, dim=-1)[track[kept]]
    angle = torch.linalg.cross(direction, mean).norm(dim=-1).clamp(max=1.0).asin()
    return float(angle.square().mean().sqrt())


def _held_still(
    imu: ImuMeasurements, t_start_s: float, t_end_s: float, biases: torch.Tensor, gravity_magnitude: float
) -> WindowInitialisation:
    """A window taken as held still (:func:`initialise_recording`): the rotation of the gyroscope less
    ``biases[:3]``, the position at the origin and zero velocity; gravity from the mean specific force
    less ``biases[3:]`` in the start frame (the rig at rest), no landmarks."""
    window = _window_samples(imu, t_start_s, t_end_s, 2)
    f64 = torch.float64
    t = window.t_s
    accelerometer = window.accelerometer.to(f64) - biases[3:]
    rotation = _rotations(_samples(t), window.gyroscope.to(f64) - biases[:3])
    gravity = -(rotation @ accelerometer.unsqueeze(-1)).squeeze(-1).mean(0)
    gravity = gravity * (gravity_magnitude / gravity.norm().clamp(min=1e-9))
    world_start = attitude_from_gravity(gravity)
    T_world_imu = torch.eye(4, dtype=f64, device=t.device).repeat(len(t), 1, 1)
    T_world_imu[:, :3, :3] = world_start @ rotation
    return _without_landmarks(t, T_world_imu, torch.zeros(len(t), 3, dtype=f64, device=t.device), gravity, biases)


@torch.no_grad()
def consistent_observations(
    imu: ImuMeasurements,
    tracks: FeatureTracks,
    rig: CameraRig,
    *,
    gate_factor: float = 8.0,
    min_gate_px: float = 15.0,
) -> torch.Tensor:
    r"""The observations consistent with their track's neighbours under the gyroscope's rotation.

    For consecutive rays :math:`a, b` of a track (references included, in time order) the pixel of
    :math:`a` moved by the rotation alone, :math:`\hat u_b = \pi(R_{ci} R_0(t_b)^\top R_0(t_a) R_{ic}\,
    \pi^{-1}(u_a))` with :math:`R_0` the integrated gyroscope at the rows' exposure times, differs from
    :math:`u_b` by the parallax of the translation between the frames (a few pixels at 20 Hz); a pair is
    inconsistent beyond ``max(min_gate_px, gate_factor × median)`` of these distances. An observation is
    rejected when both its pairs are inconsistent, or, at either end of its track, when its one pair is
    and its neighbour's other pair is not (then the end, not the neighbour, is the odd one; a track of
    two inconsistent rays loses its observation). A rejected reference rejects its whole track (the
    others are parametrised on it). Rays whose exposure lies outside the IMU samples are kept.

    Args:
        imu: unbatched IMU samples (the gyroscope; its bias matters little over a frame interval); those
            its mask marks absent are left out.
        tracks: unbatched feature tracks.
        rig: the camera rig (intrinsics, ``T_cam_imu``, time shift, line delay).
        gate_factor: the gate in medians of the pair distances.
        min_gate_px: the smallest gate, px.

    Returns:
        bool ``(O,)``: True for the observations kept (``tracks.mask`` is not consulted).

    Raises:
        ShapeError: batched tracks.
    """
    if tracks.t_cam_s.ndim != 1:
        raise ShapeError(f"tracks.t_cam_s must have shape (O,) (unbatched tracks), got {tuple(tracks.t_cam_s.shape)}")
    f64 = torch.float64
    count = tracks.reference_t_cam_s.shape[-1]
    pixels = torch.cat([tracks.reference_pixels, tracks.pixels]).to(f64)
    track = torch.cat([torch.arange(count, device=tracks.landmark.device), tracks.landmark])
    t_ray = rig.exposure_time(torch.cat([tracks.reference_t_cam_s, tracks.t_cam_s]), pixels[:, 1]).detach()
    imu = imu.present()
    t = imu.t_s
    gyroscope = imu.gyroscope.to(f64)
    covered = (t_ray >= t[0]) & (t_ray <= t[-1])
    rotation_ray = _rotations_at(_queries(t, t_ray.clamp(t[0], t[-1])), gyroscope, _rotations(_samples(t), gyroscope))
    cam_imu = rig.T_cam_imu().detach().to(f64)
    rotation_ci = cam_imu[:3, :3]
    ray_start = rotation_ray @ (rotation_ci.T @ rig.camera.unproject(pixels).detach().to(f64).unsqueeze(-1))  # (R, 3, 1)

    # Rays by track, then time; pairs of neighbours within a track.
    by_time = torch.argsort(t_ray, stable=True)
    order = by_time[torch.argsort(track[by_time], stable=True)]
    same = track[order[1:]] == track[order[:-1]]
    a, b = order[:-1][same], order[1:][same]
    moved = rotation_ci @ rotation_ray[b].mT @ ray_start[a]
    predicted, valid = rig.camera.project(moved.squeeze(-1))
    distance = torch.where(valid, (predicted.detach() - pixels[b]).norm(dim=-1), torch.full_like(t_ray[b], math.inf))
    both_covered = covered[a] & covered[b]
    if bool(both_covered.any()):
        gate = max(min_gate_px, gate_factor * float(distance[both_covered & torch.isfinite(distance)].median()))
    else:
        gate = math.inf
    bad = (distance > gate) & both_covered  # (P,)

    rays = len(t_ray)
    bad_next = torch.zeros(rays, dtype=torch.bool, device=t_ray.device)  # pair (ray, its successor) inconsistent
    bad_prev = torch.zeros(rays, dtype=torch.bool, device=t_ray.device)
    has_next = torch.zeros(rays, dtype=torch.bool, device=t_ray.device)
    has_prev = torch.zeros(rays, dtype=torch.bool, device=t_ray.device)
    bad_next[a], bad_prev[b], has_next[a], has_prev[b] = bad, bad, True, True
    successor = torch.full((rays,), -1, dtype=torch.int64, device=t_ray.device)
    predecessor = torch.full((rays,), -1, dtype=torch.int64, device=t_ray.device)
    successor[a], predecessor[b] = b, a
    # The neighbour's other pair: consistent (False) or inconsistent, and missing (a two-ray track) counts as inconsistent.
    next_other_bad = torch.where(has_next, bad_next[successor.clamp(min=0)] | ~has_next[successor.clamp(min=0)], torch.ones_like(has_next))
    prev_other_bad = torch.where(
        has_prev, bad_prev[predecessor.clamp(min=0)] | ~has_prev[predecessor.clamp(min=0)], torch.ones_like(has_prev)
    )
    rejected = (bad_prev & bad_next) | (bad_next & ~has_prev & ~next_other_bad) | (bad_prev & ~has_next & ~prev_other_bad)
    # A two-ray track whose pair is inconsistent: neither end can be blamed, so its observation goes.
    rejected |= bad_prev & ~has_next & prev_other_bad & ~has_prev[predecessor.clamp(min=0)]
    reference_rejected = rejected[:count]
    return ~rejected[count:] & ~reference_rejected[tracks.landmark]
