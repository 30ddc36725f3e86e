r"""Initial values of a camera-IMU calibration, computed from the raw data alone.

The joint refinement (:class:`~torchspline.residuals.SplineFusionObjective`) needs a starting point
close enough to converge. This module builds one from the measurements, never from known answers,
in the order Kalibr's ``kalibr_calibrate_imu_camera`` does:

1. :func:`target_poses_pnp`: each frame's camera pose ``T_cam_target`` from the target corners (a
   homography or kornia's DLT, then Levenberg-Marquardt on the reprojection error).
2. A spline of ``T_target_cam`` through those poses (:func:`~torchspline.fit.fit_pose_spline`), in camera
   time; the world frame is the target frame. Its ``angular_velocity_body`` is the camera's angular
   velocity in the camera frame.
3. :func:`estimate_time_offset`: a first Kalibr ``timeshift_cam_imu`` (:math:`t_{imu} = t_{cam} + \tau`)
   by cross-correlating :math:`|\omega_{cam}|` with :math:`|\omega_{imu}|`, which do not depend on the
   unknown rotation between the sensors.
4. :func:`refine_offset_and_rotation`: the offset and the rotation ``R_cam_imu`` with
   :math:`\omega_{cam} = R_{cam,imu}\,\omega_{imu}` (:func:`align_rotation`, Kabsch) together.
5. :func:`initial_gravity_and_bias` and :func:`initial_gyroscope_bias`: gravity in the target frame and
   constant biases by linear least squares.

:func:`initialise_camera_imu` runs all five; :func:`initialise_imu_on_trajectory` steps 3 to 5 on a
given trajectory, and :func:`initialise_imus_on_trajectories` the same for many sequences at once.
The translation of ``T_cam_imu`` starts at zero: it is observable only through the accelerometer's
lever-arm terms, which the joint refinement estimates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from kornia.geometry.calibration import solve_pnp_dlt
from kornia.geometry.homography import find_homography_dlt

from ._validation import check_shape
from .camera import CameraModel
from .errors import ShapeError, TorchsplineError
from .fit import PoseFitReport, fit_pose_spline
from .lie import cross3, inverse_se3, left_perturb_parts, mat_t_vec, matvec, pose_from_parts
from .records import TargetObservations
from .spline import SE3Spline, SplineEvaluation, SplitSpline

__all__ = [
    "InitialisationError",
    "IllConditionedError",
    "InitialCalibration",
    "target_poses_pnp",
    "align_rotation",
    "align_rotation_at_offset",
    "refine_offset_and_rotation",
    "estimate_time_offset",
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

# The half-width of the offsets the IMU initialisation searches around the correlation's (s), and the
# spline queries per evaluation in the grid of offsets _search_offsets tries.
_SEARCH_S = 0.05
_SEARCH_QUERIES = 65536

# Frames whose target points have a smallest-to-largest spread ratio below this are treated as planar
# and initialised from a homography; kornia's DLT needs points well off any plane (see _initial_poses).
_PLANARITY_RATIO = 1e-2


class InitialisationError(TorchsplineError):
    """The data, or an argument, do not allow an initial calibration to be computed."""


class IllConditionedError(InitialisationError):
    """The motion does not determine the quantity asked for (too little excitation of some axis)."""


def _check_positive(value: object, name: str, unit: str) -> float:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        number = math.nan
    if isinstance(value, bool) or not math.isfinite(number) or number <= 0:
        raise InitialisationError(f"{name} must be a positive number{unit}, got {value!r}")
    return number


def _check_times(t: torch.Tensor, name: str, minimum: int) -> int:
    count = check_shape(t, name, ("M",), minimum={"M": minimum})["M"]
    if t.dtype != torch.float64:
        raise ShapeError(f"{name} must be float64 seconds, got dtype {t.dtype}")
    if not bool(torch.isfinite(t).all()) or not bool((t[1:] > t[:-1]).all()):
        raise InitialisationError(f"{name} must be finite and strictly increasing, got {t.tolist()[:8]}...")
    return count


# --------------------------------------------------------------------------------------------------
# Per-frame target poses


def _plane_frames(points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each frame's best-fitting plane through its valid points as ``T_plane_target`` ``(F, 4, 4)``
    (the plane's normal is its z axis, its origin the points' centroid) and the planarity ratio
    ``(F,)``: the smallest over the largest standard deviation of the points about their centroid."""
    weight = mask.to(points.dtype).unsqueeze(-1)
    centroid = (weight * points).sum(-2) / weight.sum(-2).clamp_min(1.0)
    centred = (points - centroid.unsqueeze(-2)) * weight
    eigenvalues, eigenvectors = torch.linalg.eigh(centred.mT @ centred)  # ascending
    first, second = eigenvectors[..., 2], eigenvectors[..., 1]
    rotation_plane_target = torch.stack([first, second, cross3(first, second)], dim=-2)  # rows: plane axes
    ratio = (eigenvalues[..., 0].clamp_min(0) / eigenvalues[..., 2].clamp_min(torch.finfo(points.dtype).tiny)).sqrt()
    return pose_from_parts(rotation_plane_target, -matvec(rotation_plane_target, centroid)), ratio


def _nearest_rotation(matrix: torch.Tensor) -> torch.Tensor:
    """The rotation ``(..., 3, 3)`` nearest ``matrix`` ``(..., 3, 3)`` in the Frobenius norm (det +1)."""
    u, _, vh = torch.linalg.svd(matrix)
    sign = torch.linalg.det(u @ vh)
    return u @ torch.diag_embed(torch.stack([torch.ones_like(sign), torch.ones_like(sign), sign], -1)) @ vh


def _homography_poses(points: torch.Tensor, normalized: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    r"""``T_cam_target`` ``(F, 4, 4)`` of (nearly) planar targets from a homography (Zhang, "A Flexible
    New Technique for Camera Calibration", TPAMI 2000, section 3.1 and appendix C).

    In plane coordinates ``(X, Y, 0)`` a normalized image point is :math:`x \sim H (X, Y, 1)^\top` with
    :math:`H = \lambda^{-1} [r_1\; r_2\; t]`: the scale comes from :math:`|r_1| = |r_2| = 1`, its sign from
    a positive depth of the plane's origin, and :math:`[r_1\; r_2\; r_1 \times r_2]` is orthonormalised by
    SVD.
    """
    plane_target, _ = _plane_frames(points, mask)
    points_plane = matvec(plane_target[..., None, :3, :3], points) + plane_target[..., None, :3, 3]
    homography = find_homography_dlt(points_plane[..., :2], normalized, weights=mask.to(points.dtype))
    h1, h2, h3 = homography.unbind(-1)
    scale = 2.0 / (h1.norm(dim=-1) + h2.norm(dim=-1))
    # The plane's origin is the points' centroid, so its depth is that of the target, which is positive.
    scale = torch.where(h3[..., 2] < 0, -scale, scale).unsqueeze(-1)
    r1, r2 = scale * h1, scale * h2
    rotation = _nearest_rotation(torch.stack([r1, r2, cross3(r1, r2)], dim=-1))
    cam_plane = pose_from_parts(rotation, scale * h3)
    return cam_plane @ plane_target


def _initial_poses(points: torch.Tensor, normalized: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Linear ``T_cam_target`` ``(F, 4, 4)``: a homography for planar frames, kornia's DLT for others.

    kornia's ``solve_pnp_dlt`` cannot take planar points, and says so: on the 6x6 grid (z = 0) it raises
    AssertionError at its default ``svd_eps = 1e-4``, and with ``svd_eps = 0`` it returns NaN poses
    (measured with kornia 0.9.2 on 20 noise-free views from 1 m). With points scattered 1 mm (1% of the
    grid spacing) off the plane it is exact again on noise-free pixels (1e-15 m). Hence the homography
    below a planarity ratio of 1e-2.
    """
    _, ratio = _plane_frames(points, mask)
    planar = ratio < _PLANARITY_RATIO
    poses = torch.empty(*points.shape[:-2], 4, 4, dtype=points.dtype, device=points.device)
    if bool(planar.any()):
        poses[planar] = _homography_poses(points[planar], normalized[planar], mask[planar])
    if bool((~planar).any()):
        other = ~planar
        identity = torch.eye(3, dtype=points.dtype, device=points.device).unsqueeze(0)
        try:
            extrinsic = solve_pnp_dlt(points[other], normalized[other], identity, weights=mask[other].to(points.dtype))
        except AssertionError as error:  # kornia's degeneracy check
            raise InitialisationError(f"kornia's DLT found the target points of a frame degenerate: {error}") from None
        bottom = torch.zeros_like(extrinsic[..., :1, :])
        bottom[..., 0, 3] = 1.0
        poses[other] = torch.cat([extrinsic, bottom], dim=-2)
    return poses


def _reprojection(
    camera: CameraModel, cam_target: torch.Tensor, delta: torch.Tensor, points: torch.Tensor, pixels: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Masked reprojection residuals ``(F, N, 2)`` of ``exp(delta) T_cam_target`` and whether every
    observed point lies in front of the camera ``(F,)``."""
    rotation, translation = left_perturb_parts(delta, cam_target)
    points_cam = matvec(rotation.unsqueeze(-3), points) + translation.unsqueeze(-2)
    predicted, valid = camera.project(points_cam)
    residual = torch.where(mask.unsqueeze(-1), predicted - pixels, torch.zeros_like(pixels))
    return residual, (valid | ~mask).all(-1)


def _refine_poses(
    camera: CameraModel, cam_target: torch.Tensor, points: torch.Tensor, pixels: torch.Tensor, mask: torch.Tensor, iterations: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Levenberg-Marquardt on a left increment of each frame's pose ``(F, 4, 4)``, at most ``iterations``
    steps per frame; returns the poses and their summed squared residuals ``(F,)`` (inf where an
    observed point lies behind the camera). A frame stops once a step lowers its cost by less than
    1e-12 of it, its cost is zero or its damping reaches 1e9; the others go on without it (on EuRoC
    imu_april most frames stop after 6 to 8 steps, where the 10 fixed steps before cost 2.3 s)."""

    def cost_of(poses: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        zero = poses.new_zeros(*poses.shape[:-2], 6)
        residual, in_front = _reprojection(camera, poses, zero, points[frames], pixels[frames], mask[frames])
        cost = residual.square().sum((-1, -2))
        return torch.where(in_front & torch.isfinite(cost), cost, torch.full_like(cost, math.inf))

    cam_target = cam_target.clone()
    cost = cost_of(cam_target, torch.arange(cam_target.shape[0], device=cam_target.device))
    damping = torch.full_like(cost, 1e-3)
    active = torch.ones_like(cost, dtype=torch.bool)
    for _ in range(iterations):
        frames = active.nonzero().squeeze(-1)
        if frames.numel() == 0:
            break
        poses, zero = cam_target[frames], cam_target.new_zeros(frames.shape[0], 6)
        sub = (points[frames], pixels[frames], mask[frames])

        # Frames are independent, so one increment shared by all of them gives every frame's own
        # Jacobian ``(F, N, 2, 6)`` in six forward-mode passes.
        def shared_residual(shared: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            residual = _reprojection(camera, poses, zero + shared, *sub)[0]
            return residual, residual

        jacobian, residual = torch.func.jacfwd(shared_residual, has_aux=True)(zero.new_zeros(6))
        jacobian, residual = jacobian.flatten(-3, -2), residual.flatten(-2)  # (F, 2N, 6), (F, 2N)
        normal = jacobian.mT @ jacobian
        gradient = (jacobian.mT @ residual.unsqueeze(-1)).squeeze(-1)
        diagonal = normal.diagonal(dim1=-2, dim2=-1)
        frame_damping = damping[frames]
        damped = normal + torch.diag_embed(frame_damping.unsqueeze(-1) * diagonal + 1e-12 * diagonal.amax(-1, keepdim=True))
        step = -torch.linalg.solve(damped, gradient)
        candidate = pose_from_parts(*left_perturb_parts(step, poses))
        old_cost, new_cost = cost[frames], cost_of(candidate, frames)
        better = new_cost < old_cost
        cam_target[frames] = torch.where(better[..., None, None], candidate, poses)
        cost[frames] = torch.where(better, new_cost, old_cost)
        frame_damping = torch.where(better, frame_damping * 0.3, frame_damping * 10.0).clamp(1e-9, 1e9)
        damping[frames] = frame_damping
        converged = better & torch.isfinite(old_cost) & (old_cost - new_cost <= 1e-12 * old_cost)
        active[frames] = ~converged & (frame_damping < 1e9) & (cost[frames] > 0)
    return cam_target, cost


# Frames per chunk of target_poses_pnp: on EuRoC imu_april (1416 frames, 2-core VM) 480 MB of peak
# memory more than the inputs in one chunk, about 370 MB in chunks of 1024, 130 MB in chunks of 256
# (0.6 s slower); the time otherwise within its noise.
_PNP_CHUNK_FRAMES = 1024


@torch.no_grad()
def target_poses_pnp(
    observations: TargetObservations,
    camera: CameraModel,
    *,
    min_points: int = 6,
    refine_iterations: int = 10,
    max_rms_px: float = 2.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r"""Each frame's camera pose from its target points (Perspective-n-Point).

    The pixels are undistorted with :meth:`CameraModel.unproject <torchspline.CameraModel.unproject>`,
    so any distortion model works. A linear pose starts each frame: from a homography for (nearly)
    planar targets (Zhang, TPAMI 2000, section 3.1), from kornia's ``solve_pnp_dlt`` otherwise, since
    kornia's DLT rejects planar points. Levenberg-Marquardt on a left se(3) increment of every frame
    (batched, Jacobians by ``torch.func.jacfwd``) then minimises the reprojection error in pixels

    .. math:: \sum_i \big|\pi(R\,p_i + t) - u_i\big|^2

    through :meth:`CameraModel.project <torchspline.CameraModel.project>`. A global shutter is assumed:
    each frame has one pose.

    Args:
        observations: the target detections; ``t_cam_s`` of shape ``(F,)``, ``pixels`` ``(F, N, 2)``,
            ``points_target`` ``(F, N, 3)``, ``mask`` ``(F, N)`` or None.
        camera: the camera's intrinsics ``(4,)`` and distortion (one camera for all frames).
        min_points: frames with fewer observed points are not solved; at least 4 (planar targets) and
            at least 6 for frames whose points are not planar (kornia's DLT).
        refine_iterations: Levenberg-Marquardt iterations at most per frame (0 keeps the linear poses).
        max_rms_px: frames whose final RMS reprojection error exceeds this (px) are marked not ok.

    Returns:
        ``(T_cam_target, ok, rms_px)``: poses ``(F, 4, 4)`` in float64 (NaN where a frame has too few
        points), which frames are usable ``(F,)`` bool, and the RMS reprojection error
        :math:`\sqrt{\tfrac1n \sum_i |r_i|^2}` in pixels ``(F,)`` (NaN where not solved).

    Raises:
        ShapeError: observations that are not of one sequence ``(F,)``, or a batched camera.
        InitialisationError: ``min_points`` below 4, a negative ``refine_iterations`` or a non-positive
            ``max_rms_px``.

    Example:
        >>> from torchspline.lie import exp_se3, inverse_se3
        >>> from torchspline.sim import grid_target
        >>> camera = CameraModel(torch.tensor([500.0, 500.0, 320.0, 240.0], dtype=torch.float64), resolution=(640, 480))
        >>> cam_target = exp_se3(torch.tensor([[-0.25, -0.25, 1.0, 0.1, -0.2, 0.3]], dtype=torch.float64))
        >>> points = grid_target(6, 6, 0.1).unsqueeze(0)
        >>> pixels, _ = camera.project(points @ cam_target[:, :3, :3].mT + cam_target[:, None, :3, 3])
        >>> data = TargetObservations(torch.zeros(1, dtype=torch.float64), pixels, points)
        >>> poses, ok, rms_px = target_poses_pnp(data, camera)
        >>> bool(ok[0]), bool((poses - cam_target).abs().max() < 1e-9), bool(rms_px[0] < 1e-9)
        (True, True, True)
    """
    check_shape(observations.t_cam_s, "observations.t_cam_s", ("F",))
    check_shape(camera.intrinsics, "camera.intrinsics", (4,))
    if isinstance(min_points, bool) or not isinstance(min_points, int) or min_points < 4:
        raise InitialisationError(f"min_points must be an int >= 4 (a homography needs 4 points), got {min_points!r}")
    if isinstance(refine_iterations, bool) or not isinstance(refine_iterations, int) or refine_iterations < 0:
        raise InitialisationError(f"refine_iterations must be a non-negative int, got {refine_iterations!r}")
    max_rms_px = _check_positive(max_rms_px, "max_rms_px", " of pixels")
    dtype = camera.intrinsics.dtype
    pixels = observations.pixels.to(dtype)
    points = observations.points_target.to(dtype)
    mask = observations.mask if observations.mask is not None else torch.ones(pixels.shape[:-1], dtype=torch.bool, device=pixels.device)
    mask = mask & torch.isfinite(pixels).all(-1) & torch.isfinite(points).all(-1)
    # Unobserved entries may hold anything (padding, NaN); give them harmless values and zero weight.
    safe_pixels = torch.where(mask.unsqueeze(-1), pixels, camera.intrinsics.detach()[..., None, 2:4].expand_as(pixels))
    normalized = camera.unproject(safe_pixels)[..., :2]
    mask = mask & torch.isfinite(normalized).all(-1)
    normalized = torch.where(mask.unsqueeze(-1), normalized, torch.zeros_like(normalized))
    points = torch.where(mask.unsqueeze(-1), points, torch.zeros_like(points))

    frames = pixels.shape[0]
    count = mask.sum(-1)
    _, ratio = _plane_frames(points, mask)
    solvable = (count >= min_points) & ((ratio < _PLANARITY_RATIO) | (count >= 6))
    cam_target = torch.full((frames, 4, 4), math.nan, dtype=torch.float64, device=pixels.device)
    rms_px = torch.full((frames,), math.nan, dtype=torch.float64, device=pixels.device)
    # In chunks of frames, each solved on its own (so the same poses), and the working memory follows the chunk.
    for index in solvable.nonzero().squeeze(-1).split(_PNP_CHUNK_FRAMES):
        start = _initial_poses(points[index], normalized[index], mask[index])
        refined, cost = _refine_poses(camera, start, points[index], pixels[index], mask[index], refine_iterations)
        cam_target[index] = refined.to(torch.float64)
        rms_px[index] = (cost / count[index].to(cost.dtype)).sqrt().to(torch.float64)
    ok = solvable & torch.isfinite(rms_px) & (rms_px <= max_rms_px) & torch.isfinite(cam_target).flatten(-2).all(-1)
    return cam_target, ok, rms_px


# --------------------------------------------------------------------------------------------------
# Rotation between the sensors


def align_rotation(
    angular_velocity_cam: torch.Tensor,
    angular_velocity_imu: torch.Tensor,
    *,
    centred: bool = True,
    min_excitation: float = 1e-2,
) -> torch.Tensor:
    r"""The rotation ``R_cam_imu`` that maps IMU angular velocities onto the camera's (Kabsch).

    .. math:: \min_{R \in SO(3),\, c} \sum_i \big|\omega_{cam,i} - R\,\omega_{imu,i} - c\big|^2, \qquad
              R = U \operatorname{diag}(1, 1, \det U V^\top) V^\top, \quad
              U S V^\top = \sum_i \bar\omega_{cam,i}\, \bar\omega_{imu,i}^\top

    (Kabsch, Acta Cryst. A32, 1976; Umeyama, TPAMI 1991, for the determinant), with
    :math:`\bar\omega` the samples minus their mean when ``centred``. The offset :math:`c = R\,b_g` absorbs a
    constant gyroscope bias :math:`b_g` in ``angular_velocity_imu``, which otherwise enters the
    cross-covariance through the mean angular velocity as :math:`M\, \mathrm{mean}(\omega_{cam})\, b_g^\top`
    (a net turn of the rig makes that large).

    The rotation is determined only if the angular velocity varies about at least two axes. The
    singular values :math:`s_1 \ge s_2 \ge s_3` of the cross-covariance measure this (for noise-free data
    they are :math:`M` times the variances of :math:`\omega` along its principal axes); :math:`s_2 < ` ``min_excitation``
    :math:`\cdot\, s_1` raises rather than return a rotation that the noise chose.

    Args:
        angular_velocity_cam: camera angular velocities in the camera frame, rad/s, ``(M, 3)``.
        angular_velocity_imu: IMU angular velocities (gyroscope readings) at the same instants, ``(M, 3)``.
        centred: remove the means first (estimate the offset ``c``).
        min_excitation: smallest admitted ``s_2 / s_1``; 0 disables the check.

    Returns:
        ``R_cam_imu``, ``(3, 3)``, a proper rotation (det +1).

    Raises:
        ShapeError: shapes other than ``(M, 3)`` with ``M >= 3``, or different ``M``.
        IllConditionedError: ``s_2 < min_excitation * s_1`` (rotation about one axis only, or none).

    Example:
        >>> from torchspline.lie import exp_so3
        >>> w_imu = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 0.0]], dtype=torch.float64)
        >>> R_cam_imu = exp_so3(torch.tensor([0.0, 0.0, torch.pi / 2], dtype=torch.float64))
        >>> torch.allclose(align_rotation(w_imu @ R_cam_imu.mT, w_imu), R_cam_imu)
        True
    """
    count = check_shape(angular_velocity_cam, "angular_velocity_cam", ("M", 3), minimum={"M": 3})
    check_shape(angular_velocity_imu, "angular_velocity_imu", ("M", 3), sizes=count)
    if isinstance(min_excitation, bool) or not (isinstance(min_excitation, (int, float)) and 0 <= min_excitation < 1):
        raise InitialisationError(f"min_excitation must be a number in [0, 1), got {min_excitation!r}")
    w_cam, w_imu = angular_velocity_cam, angular_velocity_imu.to(angular_velocity_cam.dtype)
    if centred:
        w_cam, w_imu = w_cam - w_cam.mean(0), w_imu - w_imu.mean(0)
    covariance = w_cam.mT @ w_imu
    u, singular, vh = torch.linalg.svd(covariance)
    if not bool(singular[1] >= min_excitation * singular[0]) or not bool(singular[0] > 0):
        raise IllConditionedError(
            "the angular velocity must vary about at least two axes to determine R_cam_imu: expected singular "
            f"values of the cross-covariance with s2 >= {min_excitation} * s1, got {singular.tolist()} "
            "(rotate the rig about all of its axes)"
        )
    return _nearest_rotation(u @ vh)


def _inside_span(spline: SE3Spline | SplitSpline, t_imu_s: torch.Tensor, timeshift: float, margin_s: float) -> torch.Tensor:
    """Which IMU samples ``(M,)`` fall inside the spline at its time ``t_imu - timeshift``, ``margin_s``
    from either end; at least 3 or an InitialisationError."""
    start, end = spline.time_range
    t_spline = t_imu_s - timeshift
    inside = (t_spline >= start + margin_s) & (t_spline <= end - margin_s)
    if int(inside.sum()) < 3:
        raise InitialisationError(
            f"expected IMU samples within the camera trajectory [{start + margin_s}, {end - margin_s}] s (camera "
            f"time, t_cam = t_imu - {timeshift}), got {int(inside.sum())} of {t_imu_s.shape[0]}"
        )
    return inside


def _camera_at_imu_times(
    camera_spline: SE3Spline | SplitSpline, t_imu_s: torch.Tensor, timeshift_cam_imu: float, margin_s: float
) -> tuple[torch.Tensor, SplineEvaluation]:
    """:func:`_inside_span`'s mask ``(M,)`` and the spline's evaluation there (``derivatives=2``)."""
    inside = _inside_span(camera_spline, t_imu_s, timeshift_cam_imu, margin_s)
    with torch.no_grad():
        evaluation = camera_spline.evaluate((t_imu_s - timeshift_cam_imu)[inside], derivatives=2)
    return inside, evaluation


def align_rotation_at_offset(
    camera_spline: SE3Spline | SplitSpline,
    t_imu_s: torch.Tensor,
    gyroscope: torch.Tensor,
    timeshift_cam_imu: float,
    *,
    margin_s: float = 0.0,
    min_excitation: float = 1e-2,
) -> torch.Tensor:
    """:func:`align_rotation` of the camera spline's angular velocity and the gyroscope at a clock offset.

    Each gyroscope sample at IMU time ``t`` is paired with the spline's ``angular_velocity_body`` at
    camera time ``t - timeshift_cam_imu`` (Kalibr's ``t_imu = t_cam + timeshift_cam_imu``); samples outside
    the spline are left out.

    Args:
        camera_spline: ``T_target_cam`` in camera time.
        t_imu_s: IMU timestamps, float64 s, ``(M,)``.
        gyroscope: angular velocity readings, rad/s, ``(M, 3)``.
        timeshift_cam_imu: seconds.
        margin_s: also leave out samples this close to either end of the spline (s).
        min_excitation: as in :func:`align_rotation`.

    Returns:
        ``R_cam_imu``, ``(3, 3)``.

    Raises:
        ShapeError: bad shapes or dtypes.
        InitialisationError: fewer than 3 IMU samples inside the spline.
        IllConditionedError: as in :func:`align_rotation`.
    """
    count = _check_times(t_imu_s, "t_imu_s", 3)
    check_shape(gyroscope, "gyroscope", (count, 3))
    inside, evaluation = _camera_at_imu_times(camera_spline, t_imu_s, float(timeshift_cam_imu), margin_s)
    return align_rotation(evaluation.angular_velocity_body, gyroscope[inside], min_excitation=min_excitation)


def refine_offset_and_rotation(
    camera_spline: SE3Spline | SplitSpline,
    t_imu_s: torch.Tensor,
    gyroscope: torch.Tensor,
    timeshift_cam_imu: float,
    *,
    search_s: float = 0.05,
    margin_s: float = 0.0,
    tolerance_s: float = 1e-5,
    min_excitation: float = 1e-2,
) -> tuple[float, torch.Tensor]:
    r"""Clock offset and ``R_cam_imu`` together, from a starting offset (e.g. :func:`estimate_time_offset`).

    Minimises the residual of the centred Kabsch fit of :func:`align_rotation` over the offset :math:`d`,

    .. math:: \min_d \min_{R, c} \sum_i \big|\omega_{cam}(t_i - d) - R\,\omega_{m,i} - c\big|^2,

    on a grid of 51 offsets over ``timeshift_cam_imu ± search_s`` and then by golden-section search
    around the best one. Both must be estimated together: over a recording, a time shift changes
    :math:`\omega` by :math:`d\,\dot\omega`, and :math:`\sum_i \dot\omega_i \omega_i^\top` is nearly
    antisymmetric, so a rotation fitted at a wrong offset partly absorbs it and a correlation at that
    rotation stays biased (by 2 to 7 ms in simulations where this joint fit was within 1.2 ms).

    Args:
        camera_spline: ``T_target_cam`` in camera time.
        t_imu_s: IMU timestamps, float64 s, ``(M,)``.
        gyroscope: angular velocity readings, rad/s, ``(M, 3)``.
        timeshift_cam_imu: starting offset (s), ``t_imu = t_cam + timeshift``.
        search_s: half-width of the searched offsets (s).
        margin_s: leave out IMU samples this close to either end of the spline (s), beyond those the
            search needs; the same samples enter every offset's fit.
        tolerance_s: width of the final bracket (s).
        min_excitation: as in :func:`align_rotation`, checked at the result.

    Returns:
        ``(timeshift_cam_imu, R_cam_imu (3, 3))``.

    Raises:
        ShapeError: bad shapes or dtypes.
        InitialisationError: fewer than 3 IMU samples inside the spline, bad keyword values, or the best
            offset on the edge of the searched range (the start was more than ``search_s`` off).
        IllConditionedError: as in :func:`align_rotation`.
    """
    count = _check_times(t_imu_s, "t_imu_s", 3)
    check_shape(gyroscope, "gyroscope", (count, 3))
    search_s = _check_positive(search_s, "search_s", " of seconds")
    tolerance_s = _check_positive(tolerance_s, "tolerance_s", " of seconds")
    start = float(timeshift_cam_imu)
    inside = _inside_span(camera_spline, t_imu_s, start, margin_s + search_s)
    times, valid = stack_padded([t_imu_s[inside]])
    start_t = torch.tensor([start], dtype=torch.float64, device=t_imu_s.device)
    offsets, edge = _search_offsets(camera_spline, times, gyroscope[inside][None], valid, start_t, search_s, tolerance_s)
    if bool(edge[0]):
        raise InitialisationError(_edge_message(start, search_s))
    timeshift = float(offsets[0])
    inside, evaluation = _camera_at_imu_times(camera_spline, t_imu_s, timeshift, margin_s)
    rotation = align_rotation(evaluation.angular_velocity_body, gyroscope[inside], min_excitation=min_excitation)
    return timeshift, rotation


def _edge_message(start: float, search_s: float) -> str:
    return (
        f"the best offset lies on the edge of the searched range {start} ± {search_s} s: expected a starting "
        "timeshift_cam_imu within search_s of the optimum; widen search_s or improve the start"
    )


def _alignment_costs(w_cam: torch.Tensor, w_imu: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per sequence, the residual sum of squares of the centred Kabsch fit of :func:`align_rotation`
    (without its excitation check), ``(..., B)`` from angular velocities ``(..., B, M, 3)`` whose rows
    ``valid`` ``(B, M)`` holds."""
    weight = valid.unsqueeze(-1).to(w_cam.dtype)
    count = weight.sum(-2, keepdim=True)
    w_imu = w_imu.to(w_cam.dtype)
    a = (w_cam - (w_cam * weight).sum(-2, keepdim=True) / count) * weight
    b = (w_imu - (w_imu * weight).sum(-2, keepdim=True) / count) * weight
    u, _, vh = torch.linalg.svd(a.mT @ b)
    rotation = _nearest_rotation(u @ vh)
    return (a - b @ rotation.mT).square().sum((-1, -2))


def _search_offsets(
    spline: SE3Spline | SplitSpline,
    t_imu_s: torch.Tensor,
    gyroscope: torch.Tensor,
    valid: torch.Tensor,
    start: torch.Tensor,
    search_s: float,
    tolerance_s: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`refine_offset_and_rotation`'s search for ``B`` sequences in lockstep, one spline
    evaluation per step for all of them.

    Args:
        spline: unbatched, or batch ``(B,)``: sequence ``b`` reads element ``b``.
        t_imu_s: ``(B, M)``, each row padded with times inside its spline for every searched offset.
        gyroscope: ``(B, M, 3)``.
        valid: ``(B, M)``, False on the padding.
        start: ``(B,)``, the starting offsets (s).
        search_s, tolerance_s: as for :func:`refine_offset_and_rotation`.

    Returns:
        ``(offsets (B,), edge (B,))``: ``edge`` where the best grid offset is an end of the grid (the
        offset is then meaningless).
    """

    def costs(offsets: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            w_cam = spline.evaluate(t_imu_s - offsets.unsqueeze(-1), derivatives=1).angular_velocity_body
        return _alignment_costs(w_cam, gyroscope, valid)

    steps = 25
    fractions = torch.arange(2 * steps + 1, dtype=torch.float64, device=start.device) / steps - 1.0
    grid = start + search_s * fractions.unsqueeze(-1)  # (2 steps + 1, B)
    # Several grid offsets per evaluation, up to _SEARCH_QUERIES times: one sequence's 51 offsets of
    # 2000 IMU samples took 51 evaluations of 3-4 ms each, where two of 26 offsets take 35 ms each.
    per_call = max(1, _SEARCH_QUERIES // t_imu_s.numel())
    grid_costs = torch.cat([costs(offsets) for offsets in grid.split(per_call)])
    best = grid_costs.argmin(0)  # the first of equal costs
    edge = (best == 0) | (best == 2 * steps)
    best = best.clamp(1, 2 * steps - 1).unsqueeze(0)
    # Golden-section search on the bracket of the best grid point (Press et al., Numerical Recipes, 10.2).
    low, high = grid.gather(0, best - 1)[0], grid.gather(0, best + 1)[0]
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    left, right = high - ratio * (high - low), low + ratio * (high - low)
    cost_left, cost_right = costs(left), costs(right)
    while True:
        open_ = high - low > tolerance_s
        if not bool(open_.any()):
            break
        to_left = open_ & (cost_left < cost_right)  # the minimum is in [low, right]
        to_right = open_ & ~(cost_left < cost_right)  # in [left, high]
        high, right, cost_right, low, left, cost_left = (
            torch.where(to_left, right, high),
            torch.where(to_left, left, right),
            torch.where(to_left, cost_left, cost_right),
            torch.where(to_right, left, low),
            torch.where(to_right, right, left),
            torch.where(to_right, cost_right, cost_left),
        )
        left = torch.where(to_left, high - ratio * (high - low), left)
        right = torch.where(to_right, low + ratio * (high - low), right)
        probe = costs(torch.where(to_left, left, right))
        cost_left = torch.where(to_left, probe, cost_left)
        cost_right = torch.where(to_right, probe, cost_right)
    return 0.5 * (low + high), edge


# --------------------------------------------------------------------------------------------------
# Clock offset


def _resample(t: torch.Tensor, values: torch.Tensor, grid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear interpolation of ``values`` ``(M, C)`` sampled at increasing ``t`` ``(M,)`` on ``grid``
    ``(...)``; zero outside ``[t[0], t[-1]]``. Returns the values ``(..., C)`` and the inside mask ``(...)``."""
    inside = (grid >= t[0]) & (grid <= t[-1])
    right = torch.searchsorted(t, grid).clamp(1, t.shape[0] - 1)
    left = right - 1
    weight = ((grid - t[left]) / (t[right] - t[left])).clamp(0.0, 1.0).unsqueeze(-1)
    resampled = values[left] + weight * (values[right] - values[left])
    return torch.where(inside.unsqueeze(-1), resampled, torch.zeros_like(resampled)), inside


# Grid points per row that one group of chunks of _lagged_sums transforms at once, which bounds its
# working memory. With one transform over the whole grid instead, the coarse offset of a simulated
# 600 s mocap recording (6M points at 0.1 ms, a 2^24-point transform) took 6.8 s and 2.5 GB of peak
# memory more than the process held; in groups of 2^18 points 1.0-1.1 s and under 30 MB (2^19: 130-140
# MB, 2^20: 320 MB, in the same time), the same offset to 1e-13 s (2-core VM).
_GROUP_POINTS = 1 << 18


def _lagged_sums(
    a: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    b: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    start: float,
    resolution: float,
    length: int,
    lags: int,
) -> tuple[torch.Tensor, float, float]:
    """The masked lagged sums of two signals resampled on the grid ``start + resolution * i``,
    ``i < length``, for :func:`estimate_time_offset`.

    Args:
        a, b: ``(t (M,), values (M, C), mean (C,))`` each: the samples, and what to subtract from the
            resampled values inside their span (zero outside).

    Returns:
        The sums over ``n`` of ``a[n] b[n + k]``, ``a[n] mb[n + k]``, ``ma[n] b[n + k]``, ``a²[n] mb[n + k]``,
        ``ma[n] b²[n + k]`` (``C`` rows each) and ``ma[n] mb[n + k]`` (one row) for ``k = -lags..lags``
        (``(5 C + 1, 2 lags + 1)``, ``ma``, ``mb`` the inside masks, ``b`` zero off the grid), and the
        grid points inside each span.

    The grid is cut into chunks, ``a`` on each correlated by FFT with the points of ``b`` it can
    meet (the chunk and ``lags`` more on either side) (Padfield, IEEE TIP 2012, for the masked sums), the
    transform sized so that nothing wraps around; groups of chunks share one batched transform (one
    batched transform took 10 ms where a single 1-D one of the same length took 30 ms), and the
    working memory follows :data:`_GROUP_POINTS`, not the recording's length.
    """
    window = 2 * lags + 1
    size = 1 << math.ceil(math.log2(min(length + 2 * lags, max(4 * window, 1 << 14))))
    step = size - 2 * lags  # a's points per chunk; with b's 2 lags more they fill the transform
    chunks = math.ceil(length / step)
    group = max(1, _GROUP_POINTS // size)
    device = a[0].device
    total, count_a, count_b = None, 0.0, 0.0

    def resampled(samples, index):
        t, values, mean = samples
        out, inside = _resample(t, values, start + resolution * index.to(torch.float64))
        inside = inside & (index >= 0) & (index < length)
        out = torch.where(inside.unsqueeze(-1), out - mean, torch.zeros_like(out))
        return out.mT, inside.to(out.dtype).unsqueeze(-2)  # (G, C, n), (G, 1, n)

    for first in range(0, chunks, group):
        offsets = step * torch.arange(first, min(first + group, chunks), device=device).unsqueeze(-1)  # (G, 1)
        values_a, mask_a = resampled(a, offsets + torch.arange(step, device=device))
        values_b, mask_b = resampled(b, offsets + torch.arange(-lags, step + lags, device=device))
        count_a += float(mask_a.sum())
        count_b += float(mask_b[..., lags : lags + step].sum())
        channels = values_a.shape[-2]
        fa = torch.fft.rfft(torch.cat([values_a, mask_a, values_a * values_a], -2), size).conj()
        fb = torch.fft.rfft(torch.cat([values_b, mask_b, values_b * values_b], -2), size)
        fa_a, fa_m, fa_aa = fa[:, :channels], fa[:, channels : channels + 1], fa[:, channels + 1 :]
        fb_b, fb_m, fb_bb = fb[:, :channels], fb[:, channels : channels + 1], fb[:, channels + 1 :]
        products = torch.cat([fa_a * fb_b, fa_a * fb_m, fa_m * fb_b, fa_aa * fb_m, fa_m * fb_bb, fa_m * fb_m], -2)
        sums = torch.fft.irfft(products, size)[..., :window].sum(0)  # lag k at index k + lags
        total = sums if total is None else total + sums
    return total, count_a, count_b


def estimate_time_offset(
    t_a: torch.Tensor,
    signal_a: torch.Tensor,
    t_b: torch.Tensor,
    signal_b: torch.Tensor,
    *,
    max_offset_s: float = 0.5,
    resolution_s: float = 1e-4,
    min_overlap: float = 0.5,
) -> float:
    r"""The clock offset :math:`d` with :math:`s_b(t + d) \approx s_a(t)`, by normalized cross-correlation.

    Sign convention: an event at time :math:`t` on clock ``a`` is at :math:`t + d` on clock ``b``, so
    :math:`d > 0` when ``signal_b`` lags ``signal_a``. With ``a`` the camera's :math:`|\omega_{cam}|` (camera
    clock) and ``b`` the gyroscope's :math:`|\omega_{imu}|` (IMU clock), :math:`d` is Kalibr's
    ``timeshift_cam_imu``, :math:`t_{imu} = t_{cam} + d`.

    Both signals are interpolated linearly on one grid of spacing ``resolution_s`` :math:`= h`; for every
    lag :math:`k` with :math:`|k| h \le` ``max_offset_s`` the correlation coefficient of :math:`s_a(t)`
    and :math:`s_b(t + k h)` is taken over the times where both exist (Padfield, "Masked object
    registration in the Fourier domain", IEEE TIP 2012: FFT correlations give every lag's masked sums at
    once). Multi-channel signals ``(M, C)`` pool the channels' covariances and variances. A parabola
    through the best lag and its two neighbours gives the sub-sample peak.

    Args:
        t_a: sample times of ``signal_a``, float64 s, strictly increasing, ``(Ma,)``.
        signal_a: ``(Ma,)`` or ``(Ma, C)``.
        t_b: sample times of ``signal_b``, float64 s, strictly increasing, ``(Mb,)``.
        signal_b: ``(Mb,)`` or ``(Mb, C)``, as many channels as ``signal_a``.
        max_offset_s: largest ``|d|`` searched (s).
        resolution_s: grid spacing (s).
        min_overlap: a lag counts only if the signals overlap over at least this fraction of the
            shorter one (guards against a spurious peak of a few samples at the edges).

    Returns:
        :math:`d` in seconds.

    Raises:
        ShapeError: bad shapes or dtypes.
        InitialisationError: non-increasing times, bad keyword values, no lag with enough overlap, a
            constant signal, or a correlation peak at ``±max_offset_s`` (the offset may lie beyond it).

    Example:
        >>> t = torch.linspace(0.0, 2.0, 401, dtype=torch.float64)
        >>> pulse = lambda s: torch.exp(-((s - 1.0) / 0.05) ** 2)
        >>> round(estimate_time_offset(t, pulse(t), t, pulse(t - 0.0123)), 4)  # b lags a by 12.3 ms
        0.0123
    """
    count_a = _check_times(t_a, "t_a", 3)
    count_b = _check_times(t_b, "t_b", 3)
    if signal_a.ndim not in (1, 2) or signal_b.ndim != signal_a.ndim:
        raise ShapeError(
            f"signal_a and signal_b must both have shape (M,) or (M, C), got {tuple(signal_a.shape)} and {tuple(signal_b.shape)}"
        )
    if signal_a.ndim == 1:
        check_shape(signal_a, "signal_a", (count_a,))
        check_shape(signal_b, "signal_b", (count_b,))
    else:
        check_shape(signal_b, "signal_b", (count_b, "C"), sizes=check_shape(signal_a, "signal_a", (count_a, "C")))
    max_offset_s = _check_positive(max_offset_s, "max_offset_s", " of seconds")
    resolution_s = _check_positive(resolution_s, "resolution_s", " of seconds")
    if resolution_s * 2 > max_offset_s:
        raise InitialisationError(f"resolution_s must be at most max_offset_s / 2 = {max_offset_s / 2}, got {resolution_s}")
    if isinstance(min_overlap, bool) or not (isinstance(min_overlap, (int, float)) and 0 < min_overlap <= 1):
        raise InitialisationError(f"min_overlap must be a fraction in (0, 1], got {min_overlap!r}")
    lags = int(round(max_offset_s / resolution_s))
    # Only b within max_offset_s of a's span can meet a.
    start, end = float(t_a[0]) - max_offset_s, float(t_a[-1]) + max_offset_s
    length = int(math.ceil((end - start) / resolution_s)) + 1
    values_a = signal_a.reshape(count_a, -1).to(torch.float64)
    values_b = signal_b.reshape(count_b, -1).to(torch.float64)
    # Means removed first: the coefficient is invariant to them, and the sums lose less to rounding
    # (the means of the samples: all of a's, b's on the grid's span, where they can meet a).
    near = (t_b >= start) & (t_b <= end)
    mean_b = values_b[near].mean(0) if bool(near.any()) else values_b.new_zeros(values_b.shape[-1])
    sums, points_a, points_b = _lagged_sums((t_a, values_a, values_a.mean(0)), (t_b, values_b, mean_b), start, resolution_s, length, lags)
    channels = values_a.shape[-1]
    sum_ab, sum_a, sum_b, sum_aa, sum_bb = sums[:-1].unflatten(0, (5, channels))
    overlap = sums[-1].round()
    n = overlap.clamp_min(1.0)
    covariance = (sum_ab - sum_a * sum_b / n).sum(0)
    variance_a = (sum_aa - sum_a.square() / n).sum(0).clamp_min(0.0)
    variance_b = (sum_bb - sum_b.square() / n).sum(0).clamp_min(0.0)
    enough = overlap >= min_overlap * min(points_a, points_b)
    valid = enough & (variance_a * variance_b > 0)
    if not bool(valid.any()):
        raise InitialisationError(
            "expected two non-constant signals that overlap, within max_offset_s = "
            f"{max_offset_s} s, over at least {min_overlap:.0%} of the shorter one; got t_a in "
            f"[{float(t_a[0])}, {float(t_a[-1])}] s and t_b in [{float(t_b[0])}, {float(t_b[-1])}] s"
        )
    scale = (variance_a * variance_b).sqrt().clamp_min(torch.finfo(torch.float64).tiny)
    correlation = torch.where(valid, covariance / scale, torch.full_like(covariance, -math.inf))
    best = int(correlation.argmax())
    if best == 0 or best == 2 * lags or not bool(valid[best - 1] & valid[best + 1]):
        raise InitialisationError(
            f"the correlation peaks at the edge of the searched offsets (d = {(best - lags) * resolution_s:+.4f} s, "
            f"max_offset_s = {max_offset_s} s): expected the offset inside the range; widen max_offset_s"
        )
    left, centre, right = correlation[best - 1 : best + 2].tolist()
    curvature = left - 2.0 * centre + right
    fraction = 0.5 * (left - right) / curvature if curvature < 0 else 0.0
    return (best - lags + fraction) * resolution_s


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
    solution = torch.linalg.lstsq(design, rhs.unsqueeze(-1)).solution.squeeze(-1)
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
) -> InitialImu:
    r"""Clock offset, IMU orientation, gravity and biases of an IMU rigidly attached to a known trajectory.

    The trajectory is a body's ``T_world_body`` on its own clock (a camera's from PnP poses, a
    motion-capture body's). Steps: a first clock offset from :math:`|\omega_{body}|` and
    :math:`|\omega_{m}|` (:func:`estimate_time_offset`), offset and rotation together
    (:func:`refine_offset_and_rotation`, searching 50 ms either side), then gravity and the accelerometer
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

    Returns:
        An :class:`InitialImu`.

    Raises:
        ShapeError: bad shapes or dtypes.
        InitialisationError: the trajectory spans two knot intervals or less, too little overlap of the
            two clocks, or an offset beyond ``max_offset_s``.
        IllConditionedError: motion that does not excite enough rotation axes.
    """
    return initialise_imus_on_trajectories(
        [trajectory], [t_imu_s], [gyroscope], [accelerometer], knot_spacing_s=knot_spacing_s, max_offset_s=max_offset_s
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
) -> list[InitialImu]:
    """:func:`initialise_imu_on_trajectory` for ``B`` sequences, with the offset search of all of them
    in lockstep (one spline evaluation per search step instead of one per step and sequence).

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

    Returns:
        One :class:`InitialImu` per sequence.

    Raises:
        As :func:`initialise_imu_on_trajectory`, for the first sequence that fails, its message prefixed
        with its label.
    """
    knot_spacing_s = _check_positive(knot_spacing_s, "knot_spacing_s", " of seconds")
    labels = labels if labels is not None else [""] * len(trajectories)
    if not len(trajectories) == len(t_imu_s) == len(gyroscope) == len(accelerometer) == len(labels):
        raise ShapeError(
            f"expected as many IMU time, gyroscope and accelerometer tensors and labels as trajectories ({len(trajectories)}), "
            f"got {len(t_imu_s)}, {len(gyroscope)}, {len(accelerometer)} and {len(labels)}"
        )

    def labelled(b: int, error: InitialisationError) -> InitialisationError:
        return type(error)(f"{labels[b]}{error}")

    starts, used = [], []
    for b, trajectory in enumerate(trajectories):
        try:
            starts.append(_first_offset(trajectory, t_imu_s[b], gyroscope[b], accelerometer[b], knot_spacing_s, max_offset_s))
            used.append(_inside_span(trajectory, t_imu_s[b], starts[-1], knot_spacing_s + _SEARCH_S))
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
                raise labelled(b, InitialisationError(_edge_message(starts[b], _SEARCH_S)))
            offsets[b] = float(found[i])
    out = []
    for b, trajectory in enumerate(trajectories):
        try:
            out.append(_imu_at_offset(trajectory, t_imu_s[b], gyroscope[b], accelerometer[b], offsets[b], knot_spacing_s))
        except InitialisationError as error:
            raise labelled(b, error) from None
    return out


def stack_padded(values: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack ``(n_i, ...)`` tensors to ``(B, max n_i, ...)``, each padded with copies of its first row,
    and the mask ``(B, max n_i)`` of its own rows."""
    length = max(v.shape[0] for v in values)
    rows = [torch.cat([v, v[:1].expand(length - v.shape[0], *v.shape[1:])]) for v in values]
    mask = torch.stack([torch.arange(length, device=v.device) < v.shape[0] for v in values])
    return torch.stack(rows), mask


def _first_offset(
    trajectory: SE3Spline | SplitSpline,
    t_imu_s: torch.Tensor,
    gyroscope: torch.Tensor,
    accelerometer: torch.Tensor,
    knot_spacing_s: float,
    max_offset_s: float,
) -> float:
    """The arguments' checks and :func:`estimate_time_offset` of the angular-velocity magnitudes."""
    count = _check_times(t_imu_s, "t_imu_s", 3)
    check_shape(gyroscope, "gyroscope", (count, 3))
    check_shape(accelerometer, "accelerometer", (count, 3))
    start, end = trajectory.time_range
    step = min(knot_spacing_s / 10.0, float((t_imu_s[-1] - t_imu_s[0]) / (count - 1)))
    # The spline's ends are the least constrained: with its first and last knot intervals, the RMS error
    # of the angular velocity was 0.047 rad/s instead of 0.016 (simulation, 0.2 s knots), and the clock
    # offset 1.8 ms off instead of 0.2 ms. They stay out of every fit below.
    t_grid = torch.arange(start + knot_spacing_s, end - knot_spacing_s, step, dtype=torch.float64, device=t_imu_s.device)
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
    return estimate_time_offset(t_grid, w_body_grid.norm(dim=-1), t_imu_s, magnitude, max_offset_s=max_offset_s)


def _imu_at_offset(
    trajectory: SE3Spline | SplitSpline,
    t_imu_s: torch.Tensor,
    gyroscope: torch.Tensor,
    accelerometer: torch.Tensor,
    timeshift: float,
    knot_spacing_s: float,
) -> InitialImu:
    """The rotation (:func:`align_rotation`), gravity and biases at the searched offset."""
    inside, evaluation = _camera_at_imu_times(trajectory, t_imu_s, timeshift, knot_spacing_s)
    gyroscope = gyroscope.to(evaluation.pose.dtype)[inside]
    R_body_imu = align_rotation(evaluation.angular_velocity_body, gyroscope)
    rotation_world_imu = evaluation.pose[..., :3, :3] @ R_body_imu
    gravity, accelerometer_bias, accelerometer_rms = initial_gravity_and_bias(
        rotation_world_imu, evaluation.acceleration_world, accelerometer.to(evaluation.pose.dtype)[inside]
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
        T_cam_imu: ``(4, 4)``; the rotation from :func:`align_rotation`, the translation zero.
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

    Steps (module docstring): PnP poses (:func:`target_poses_pnp`), a cubic :class:`~torchspline.SE3Spline`
    of ``T_target_cam`` through the usable ones (:func:`~torchspline.fit.fit_pose_spline`), a first clock
    offset from :math:`|\omega_{cam}|` and :math:`|\omega_{m}|` (:func:`estimate_time_offset`), offset and
    rotation together (:func:`refine_offset_and_rotation`, searching 50 ms either side), then gravity,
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
        min_points: as in :func:`target_poses_pnp`.
        max_rms_px: as in :func:`target_poses_pnp`.

    Returns:
        An :class:`InitialCalibration`.

    Raises:
        ShapeError: bad shapes or dtypes.
        InitialisationError: fewer than 4 usable frames, usable frames over two knot intervals or less,
            too little overlap of the two clocks, an offset beyond ``max_offset_s``, or a first offset
            more than 50 ms from the refined one.
        IllConditionedError: motion that does not excite enough rotation axes.
    """
    count = _check_times(t_imu_s, "t_imu_s", 3)
    check_shape(gyroscope, "gyroscope", (count, 3))
    check_shape(accelerometer, "accelerometer", (count, 3))
    knot_spacing_s = _check_positive(knot_spacing_s, "knot_spacing_s", " of seconds")
    cam_target, ok, rms_px = target_poses_pnp(observations, camera, min_points=min_points, max_rms_px=max_rms_px)
    if int(ok.sum()) < 4:
        raise InitialisationError(
            f"expected at least 4 frames with a usable target pose, got {int(ok.sum())} of {ok.shape[0]} "
            f"(per-frame RMS reprojection errors: {rms_px.tolist()[:10]}...)"
        )
    t_cam = observations.t_cam_s[ok]
    camera_spline, camera_fit = fit_pose_spline(t_cam, inverse_se3(cam_target[ok]), knot_spacing_s, tolerance=START_TOLERANCE)
    imu_start = initialise_imu_on_trajectory(
        camera_spline, t_imu_s, gyroscope, accelerometer, knot_spacing_s=knot_spacing_s, max_offset_s=max_offset_s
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
