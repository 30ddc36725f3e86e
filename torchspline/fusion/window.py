"""The closed-form visual-inertial initialisation of one window of IMU samples and rays (:func:`closed_form_initialisation`)."""

from __future__ import annotations

import contextlib
import dataclasses
import math
from typing import NamedTuple

import torch

from .._preintegration import (
    _at_times,
    _gyroscope_bias_jacobians,
    _hermite,
    _integrals,
    _preintegrate,
    _Queries,
    _queries,
    _Samples,
    _samples,
)
from .._validation import check_shape
from ..errors import ShapeError, TorchsplineError
from ..lie import hat_so3, inverse_se3
from ..records import FeatureTracks, ImuMeasurements
from ..rig import CameraRig
from .gravity import FusionInitialisationError, _window_samples, attitude_from_gravity

__all__ = ["WindowInitialisation", "closed_form_initialisation"]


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
    bisection; in the "hard case", where :math:`|g(\lambda)|` stays below :math:`G` up to the smallest
    eigenvalue, :math:`\lambda` is that eigenvalue and its eigenvector's component fills the sphere.
    """
    eigenvalues, vectors = torch.linalg.eigh(matrix)
    coefficients = vectors.T @ right
    # The bisection on Python floats: about 60 halvings of 3 numbers, which as torch operations (and a
    # synchronising float() each) took 2.7 ms a call.
    values, parts = eigenvalues.tolist(), coefficients.tolist()
    smallest = values[0]
    low, high = smallest - math.hypot(*parts) / magnitude - 1.0, smallest
    for _ in range(200):
        middle = 0.5 * (low + high)
        if middle in (low, high):
            break
        norm = math.hypot(*(c / (v - middle) for c, v in zip(parts, values)))
        low, high = (middle, high) if norm < magnitude else (low, middle)
    along = [c / (v - low) for c, v in zip(parts, values)]
    rest = math.hypot(*along[1:])
    if math.hypot(*along) < magnitude * (1.0 - 1e-9) and rest < magnitude:  # below it by more than the bisection's last step
        # The "hard case" (s orthogonal to the smallest eigenvector, to rounding): |g(λ)| stays below G
        # up to λ = λ_min, and the minimum is g(λ_min) plus the smallest eigenvector's share of the
        # sphere (rescaling g(λ_min) instead, as this did, missed it: 102.8 against 86.0 in the test).
        along[0] = math.copysign(math.sqrt(magnitude * magnitude - rest * rest), parts[0])
    gravity = vectors @ torch.tensor(along, dtype=vectors.dtype, device=vectors.device)
    return gravity * (magnitude / gravity.norm())  # exactly on the sphere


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


@dataclasses.dataclass
class _WindowGeometry:
    """A window's samples and rays, which the closed form's steps re-integrate for each estimate of the
    biases: the :class:`~torchspline._preintegration._Samples` of its ``N`` sample times, the readings
    ``gyroscope`` and ``accelerometer`` ``(N, 3)``, the rays in the IMU frame ``ray_imu`` ``(R, 3, 1)`` (not
    normalised) and the camera centre in the IMU frame ``lever`` ``(3,)``, ``t_ic``."""

    samples: _Samples
    gyroscope: torch.Tensor
    accelerometer: torch.Tensor
    ray_imu: torch.Tensor
    lever: torch.Tensor
    # The last call of at(): its biases, rays, queries and results. The linear solves and the accelerometer
    # bias's columns ask again for the same biases and rays: initialising EuRoC imu_april's corners as
    # tracks integrated 766 times instead of 1242 (and each Gauss-Newton step's rotations once instead of
    # twice), 10.4 against 11.2 s (medians of 8 processes alternating with the code before, 2-core CI VM),
    # the same results to the bit.
    _last: tuple | None = dataclasses.field(default=None, repr=False, compare=False)

    def at(self, bias: torch.Tensor, rays: torch.Tensor, queries: _Queries):
        """Unit rays ``d`` ``(Q, 3)`` and camera centres ``b = Δp + R_0 t_ic`` ``(Q, 3)`` (the centre less
        ``M θ``) in the start frame of the rays ``rays`` (int64 ``(Q,)``, their ``queries``), the rays'
        rotations ``R_0(t)`` ``(Q, 3, 3)``, and the integrals at the samples (:func:`_preintegrate`'s),
        for the biases ``bias`` = (gyroscope, accelerometer) ``(6,)``. The results of the last call come
        back for the same biases, ``rays`` and ``queries`` objects: not to be modified."""
        last = self._last
        if last is not None and last[1] is rays and last[2] is queries and torch.equal(last[0], bias):
            return last[3]
        gyro = self.gyroscope - bias[:3]
        rotation, delta_p, delta_v = _preintegrate(self.samples, gyro, self.accelerometer - bias[3:])
        rotation_ray, delta_p_ray = _at_times(queries, gyro, rotation, delta_p, delta_v)
        direction = torch.nn.functional.normalize((rotation_ray @ self.ray_imu[rays]).squeeze(-1), dim=-1)
        centre = delta_p_ray + (rotation_ray @ self.lever.unsqueeze(-1)).squeeze(-1)
        found = direction, centre, rotation_ray, (rotation, delta_p, delta_v)
        self._last = (bias.clone(), rays, queries, found)
        return found


def _ray_residuals(
    geometry: _WindowGeometry,
    rays: torch.Tensor,
    queries: _Queries,
    bias: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor | None,
    gyroscope_jacobian: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Per ray of ``rays`` (int64 ``(Q,)``, their ``queries``), for the biases ``bias`` ``(6,)`` and
    ``target`` ``(Q, 3)`` = the ray's landmark less ``M θ``: the residual ``(Q, 3)``, its Jacobian in the
    landmark ``(Q, 3, 3)``, the offset r = x - c ``(Q, 3)`` and, with ``gyroscope_jacobian``, the
    residual's Jacobian in the gyroscope bias ``(Q, 3, 3)`` (else None).

    With ``weight`` ``(Q,)`` the linear residual w^½ P r; else the angular one P r / |r|, whose Jacobian is
    P (I - r̂ r̂ᵀ) / |r| and which, unlike the linear one, has no pull towards shorter rays from the
    pixel noise. A residual P v (v = w^½ r, or r̂) moves with the ray d by -(dᵀv) I - d vᵀ and with the
    centre c by minus its landmark Jacobian; d and c move with the bias through R_0(t) and Δp(t)
    (:func:`~torchspline._preintegration._gyroscope_bias_jacobians`).
    """
    direction, centre, rotation_ray, integrals = geometry.at(bias, rays, queries)
    eye = torch.eye(3, dtype=target.dtype, device=target.device)
    projector = eye - direction.unsqueeze(-1) * direction.unsqueeze(-2)
    offset = target - centre
    if weight is not None:
        jacobian = weight.sqrt()[:, None, None] * projector
        projected = weight.sqrt().unsqueeze(-1) * offset
    else:
        distance = offset.norm(dim=-1, keepdim=True).clamp(min=1e-9)
        projected = offset / distance
        jacobian = projector @ (eye - projected.unsqueeze(-1) * projected.unsqueeze(-2)) / distance.unsqueeze(-1)
    residual = (projector @ projected.unsqueeze(-1)).squeeze(-1)
    if not gyroscope_jacobian:
        return residual, jacobian, offset, None
    gyro, accel = geometry.gyroscope - bias[:3], geometry.accelerometer - bias[3:]
    right, d_position = _gyroscope_bias_jacobians(geometry.samples, queries, gyro, accel, integrals[0])
    ray = geometry.ray_imu[rays]  # (Q, 3, 1); |R_0 r| = |r|
    d_direction = -(projector @ rotation_ray @ hat_so3(ray.squeeze(-1)) @ right) / ray.norm(dim=-2, keepdim=True)
    d_centre = d_position - rotation_ray @ hat_so3(geometry.lever) @ right
    along = (direction * projected).sum(-1)[:, None, None]
    by_direction = -along * eye - direction.unsqueeze(-1) * projected.unsqueeze(-2)
    return residual, jacobian, offset, by_direction @ d_direction - jacobian @ d_centre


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
    Jacobian in closed form: the preintegration's derivatives for the gyroscope, which turns the rays and
    moves the centres, and for the accelerometer, on which the camera centres depend linearly). The
    angular residual matters: with pixel noise the linear one (even reweighted) pulls the solution
    towards shorter rays, and over a 2 s window the metric scale is weakly observable (handheld motion
    accelerates smoothly), so that pull cost 10-40 cm;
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

    geometry = _WindowGeometry(samples, gyroscope, accelerometer, ray_imu, imu_cam[:3, 3])

    # Usable tracks: enough rays and parallax (rays compared in the start frame), the longest first.
    direction = geometry.at(bias, torch.arange(len(track), device=t.device), every_ray)[0]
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

    def biases_of(theta: torch.Tensor) -> torch.Tensor:
        full = bias.clone()
        if len(theta) > 6:
            full[estimated] = theta[6:]
        return full

    def residuals(points: torch.Tensor, theta: torch.Tensor, weight: torch.Tensor | None, gyroscope_jacobian: bool = False):
        """:func:`_ray_residuals` of the kept rays at landmarks ``points`` and unknowns ``theta``."""
        target = points[index] - (design @ theta[:6].unsqueeze(-1)).squeeze(-1)
        return _ray_residuals(geometry, kept, kept_rays, biases_of(theta), target, weight, gyroscope_jacobian)

    def step(points: torch.Tensor, theta: torch.Tensor, weight: torch.Tensor | None, magnitude: float | None):
        """One Gauss-Newton step (exact for the linear residual), landmarks eliminated by their 3x3 blocks."""
        size = len(theta)
        gyroscope_columns = [which for which in (estimated if size > 6 else []) if which < 3]
        residual, jacobian_x, _, by_gyroscope = residuals(points, theta, weight, gyroscope_jacobian=bool(gyroscope_columns))
        columns = [-jacobian_x @ design]
        if size > 6 and max(estimated) >= 3:
            # The accelerometer bias moves the camera centres alone, linearly: Δp less (∬ R) b_a, so
            # the offsets x - c by (∬ R) b_a. Its columns in closed form; the gyroscope's turn the rays too.
            rotations = geometry.at(biases_of(theta), kept, kept_rays)[3][0]  # the residuals' integration, again
            rotation_integral, slope = _integrals(samples, rotations.flatten(-2))
            offset_by_bias = _hermite(kept_rays, rotation_integral, slope).unflatten(-1, (3, 3))  # (R, 3, 3)
        for which in estimated if size > 6 else []:
            if which >= 3:
                columns.append(jacobian_x @ offset_by_bias[..., which - 3 : which - 2])
            else:
                columns.append(by_gyroscope[..., which : which + 1])
        jacobian_theta = torch.cat(columns, -1)  # (R, 3, size)
        jx_t = jacobian_x.transpose(-1, -2)
        block = torch.zeros(landmarks, 3, 3, dtype=f64, device=t.device).index_add_(0, index, jx_t @ jacobian_x)
        # Depth along a ray is constrained by parallax alone: a whisker of damping keeps the block regular.
        block = block + 1e-9 * block.diagonal(dim1=-2, dim2=-1).sum(-1)[:, None, None] * eye
        coupling = torch.zeros(landmarks, 3, size, dtype=f64, device=t.device).index_add_(0, index, jx_t @ jacobian_theta)
        right_x = -torch.zeros(landmarks, 3, dtype=f64, device=t.device).index_add_(0, index, (jx_t @ residual.unsqueeze(-1)).squeeze(-1))
        # Sums over rays and landmarks as single matrix products of the stacked rows: for 3,000 rays
        # and 12 unknowns 0.48 ms against 2.0 ms for a batched product and a sum (2-core CI VM).
        rows_theta = jacobian_theta.reshape(-1, size)
        normal = rows_theta.T @ rows_theta
        right_theta = -(rows_theta.T @ residual.reshape(-1))
        block_inverse = torch.linalg.inv(block)
        coupling_rows = coupling.reshape(-1, size)
        reduced = normal - coupling_rows.T @ (block_inverse @ coupling).reshape(-1, size)
        reduced_right = right_theta - coupling_rows.T @ (block_inverse @ right_x.unsqueeze(-1)).reshape(-1)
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
        weighted, _, offset, _ = residuals(points, theta, linear)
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

    rotation, delta_p, delta_v = geometry.at(final_bias, kept[:0], kept_rays.select(kept[:0]))[3]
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
