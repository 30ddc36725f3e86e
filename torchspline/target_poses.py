r"""Each frame's camera pose from the calibration target's corners (Perspective-n-Point).

The first step of a camera-IMU calibration's initialisation (:mod:`torchspline.initialisation`): a
homography (Zhang) for a (nearly) planar target or kornia's DLT otherwise, then Levenberg-Marquardt
on the reprojection error; a frame whose error stays above a threshold is flagged, not used.
"""

from __future__ import annotations

import math

import torch
from kornia.geometry.calibration import solve_pnp_dlt
from kornia.geometry.homography import find_homography_dlt

from ._term_linearisation import zero_unmasked
from ._validation import check_positive, check_shape
from .camera import CameraModel
from .errors import InitialisationError
from .lie import cross3, hat_so3, left_perturb_parts, matvec, nearest_rotation, pose_from_parts
from .records import TargetObservations

__all__ = ["target_poses_pnp"]

# Frames whose target points have a smallest-to-largest spread ratio below this are treated as planar
# and initialised from a homography; kornia's DLT needs points well off any plane (see _initial_poses).
_PLANARITY_RATIO = 1e-2
# Frames below this planarity ratio but above _PLANARITY_RATIO also start from their plane's homography:
# kornia's DLT on a 6x6 grid with one corner 1 cm (ratio 0.018) off its plane left 3 of 5 noise-free frames
# at 79 px, from which the refinement did not recover; from the homography, exact.
_NEAR_PLANAR_RATIO = 0.1
# And frames whose points are (nearly) on a line, a middle-to-largest spread ratio below this, are not
# solved at all: a homography of collinear points is all NaN (a row of an occluded grid), and the
# rotation from it failed the whole call with a LinAlgError.
_LINE_RATIO = 5e-2


def _plane_frames(points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each frame's best-fitting plane through its valid points as ``T_plane_target`` ``(F, 4, 4)``
    (the plane's normal is its z axis, its origin the points' centroid), the planarity ratio
    ``(F,)``: the smallest over the largest standard deviation of the points about their centroid,
    the line ratio ``(F,)``: the middle one over the largest, and the line ratio left when one point
    is taken out, the smallest over the points ``(F,)`` (a line and one more point)."""
    weight = mask.to(points.dtype).unsqueeze(-1)
    centroid = (weight * points).sum(-2) / weight.sum(-2).clamp_min(1.0)
    centred = (points - centroid.unsqueeze(-2)) * weight
    eigenvalues, eigenvectors = torch.linalg.eigh(centred.mT @ centred)  # ascending
    first, second = eigenvectors[..., 2], eigenvectors[..., 1]
    rotation_plane_target = torch.stack([first, second, cross3(first, second)], dim=-2)  # rows: plane axes
    largest = eigenvalues[..., 2].clamp_min(torch.finfo(points.dtype).tiny)
    ratio, line = (eigenvalues[..., 0].clamp_min(0) / largest).sqrt(), (eigenvalues[..., 1].clamp_min(0) / largest).sqrt()
    line_without_one = torch.cat([_line_without_one(c, m) for c, m in zip(centred.split(_PNP_CHUNK_FRAMES), mask.split(_PNP_CHUNK_FRAMES))])
    return pose_from_parts(rotation_plane_target, -matvec(rotation_plane_target, centroid)), ratio, line, line_without_one


def _line_without_one(centred: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The smallest over the valid points of the line ratio left when that point is taken out, ``(F,)``,
    from the points about their centroid ``(F, N, 3)`` (zero where invalid); in chunks of frames by the
    caller, since it holds a 3 x 3 scatter per point (10,000 frames of 144 corners: 284 MB at once)."""
    # Without point k the scatter is S - n / (n - 1) d_k d_k^T, d_k = p_k - centroid (for n > 1 points).
    count = mask.sum(-1).to(centred.dtype).clamp_min(2.0)[..., None, None, None]
    without = (centred.mT @ centred).unsqueeze(-3) - count / (count - 1) * (centred.unsqueeze(-1) @ centred.unsqueeze(-2))
    spread = torch.linalg.eigvalsh(without)  # (F, N, 3), ascending
    left = (spread[..., 1].clamp_min(0) / spread[..., 2].clamp_min(torch.finfo(centred.dtype).tiny)).sqrt()
    return torch.where(mask, left, torch.full_like(left, math.inf)).amin(-1)


def _homography_poses(points: torch.Tensor, normalized: torch.Tensor, mask: torch.Tensor, plane_target: torch.Tensor) -> torch.Tensor:
    r"""``T_cam_target`` ``(F, 4, 4)`` of (nearly) planar targets from a homography (Zhang, "A Flexible
    New Technique for Camera Calibration", TPAMI 2000, section 3.1 and appendix C).

    In plane coordinates ``(X, Y, 0)`` a normalized image point is :math:`x \sim H (X, Y, 1)^\top` with
    :math:`H = \lambda^{-1} [r_1\; r_2\; t]`: the scale comes from :math:`|r_1| = |r_2| = 1`, its sign from
    a positive depth of the plane's origin, and :math:`[r_1\; r_2\; r_1 \times r_2]` is orthonormalised by
    SVD. ``plane_target`` ``(F, 4, 4)``: the frames' planes (:func:`_plane_frames`).
    """
    points_plane = matvec(plane_target[..., None, :3, :3], points) + plane_target[..., None, :3, 3]
    homography = find_homography_dlt(points_plane[..., :2], normalized, weights=mask.to(points.dtype))
    finite = torch.isfinite(homography).flatten(-2).all(-1)  # a degenerate frame: NaN pose, not a failed SVD
    homography = torch.where(finite[..., None, None], homography, torch.eye(3, dtype=homography.dtype, device=homography.device))
    h1, h2, h3 = homography.unbind(-1)
    scale = 2.0 / (h1.norm(dim=-1) + h2.norm(dim=-1))
    # The plane's origin is the points' centroid, so its depth is that of the target, which is positive.
    scale = torch.where(h3[..., 2] < 0, -scale, scale).unsqueeze(-1)
    r1, r2 = scale * h1, scale * h2
    rotation = nearest_rotation(torch.stack([r1, r2, cross3(r1, r2)], dim=-1))
    cam_plane = pose_from_parts(rotation, scale * h3)
    return torch.where(finite[..., None, None], cam_plane @ plane_target, torch.full_like(plane_target, math.nan))


def _initial_poses(
    points: torch.Tensor, normalized: torch.Tensor, mask: torch.Tensor, plane_target: torch.Tensor, ratio: torch.Tensor
) -> torch.Tensor:
    """Linear ``T_cam_target`` ``(F, 4, 4)``: a homography for planar frames, kornia's DLT for others;
    ``plane_target`` ``(F, 4, 4)`` and ``ratio`` ``(F,)``: the frames' planes and planarity ratios
    (:func:`_plane_frames`).

    kornia's ``solve_pnp_dlt`` cannot take planar points, and says so: on the 6x6 grid (z = 0) it raises
    AssertionError at its default ``svd_eps = 1e-4``, and with ``svd_eps = 0`` it returns NaN poses
    (measured with kornia 0.9.2 on 20 noise-free views from 1 m). With points scattered 1 mm (1% of the
    grid spacing) off the plane it is exact again on noise-free pixels (1e-15 m). Hence the homography
    below a planarity ratio of 1e-2.
    """
    planar = ratio < _PLANARITY_RATIO
    poses = torch.empty(*points.shape[:-2], 4, 4, dtype=points.dtype, device=points.device)
    if bool(planar.any()):
        poses[planar] = _homography_poses(points[planar], normalized[planar], mask[planar], plane_target[planar])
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


def _camera_points(rotation: torch.Tensor, translation: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Target points ``(F, N, 3)`` in the camera frames of ``(R (F, 3, 3), t (F, 3))``."""
    return matvec(rotation.unsqueeze(-3), points) + translation.unsqueeze(-2)


def _reprojection(
    camera: CameraModel, cam_target: torch.Tensor, delta: torch.Tensor, points: torch.Tensor, pixels: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Masked reprojection residuals ``(F, N, 2)`` of ``exp(delta) T_cam_target`` and whether every
    observed point lies in front of the camera ``(F,)``."""
    predicted, valid = camera.project(_camera_points(*left_perturb_parts(delta, cam_target), points))
    return zero_unmasked(predicted - pixels, mask), (valid | ~mask).all(-1)


def _linearised_reprojection(
    camera: CameraModel, cam_target: torch.Tensor, points: torch.Tensor, pixels: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """:func:`_reprojection`'s residuals ``(F, N, 2)`` at ``delta = 0`` with their Jacobian in it
    ``(F, N, 2, 6)``, in closed form: a left increment moves a camera-frame point ``x`` by
    ``[I, -[x]x] delta``. None where the camera's parameters are estimated."""
    points_cam = _camera_points(cam_target[..., :3, :3], cam_target[..., :3, 3], points)
    found = camera.project_with_jacobian(points_cam)
    if found is None:
        return None
    predicted, _, d_pixels = found
    eye = torch.eye(3, dtype=points_cam.dtype, device=points_cam.device).expand(*points_cam.shape[:-1], 3, 3)
    jacobian = d_pixels @ torch.cat([eye, -hat_so3(points_cam)], -1)
    return zero_unmasked(predicted - pixels, mask), zero_unmasked(jacobian, mask)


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

        found = _linearised_reprojection(camera, poses, *sub)
        if found is not None:
            residual, jacobian = found
        else:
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
    max_rms_px = check_positive(max_rms_px, "max_rms_px", " of pixels", InitialisationError)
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
    plane_target, ratio, line, line_without_one = _plane_frames(points, mask)
    # A line of points and one more fix no homography (no 4 of them in general position), and left
    # PnP local minima 37 deg off at 0.04-1.86 px (a grid column and one corner): refused as a line is.
    solvable = (
        (count >= min_points) & ((ratio < _PLANARITY_RATIO) | (count >= 6)) & (line >= _LINE_RATIO) & (line_without_one >= _LINE_RATIO)
    )
    cam_target = torch.full((frames, 4, 4), math.nan, dtype=torch.float64, device=pixels.device)
    rms_px = torch.full((frames,), math.nan, dtype=torch.float64, device=pixels.device)
    # In chunks of frames, each solved on its own (so the same poses), and the working memory follows the chunk.
    for index in solvable.nonzero().squeeze(-1).split(_PNP_CHUNK_FRAMES):
        start = _initial_poses(points[index], normalized[index], mask[index], plane_target[index], ratio[index])
        refined, cost = _refine_poses(camera, start, points[index], pixels[index], mask[index], refine_iterations)
        # Nearly planar frames sent to the DLT also start from their plane's homography; the better kept.
        near = index[(ratio[index] >= _PLANARITY_RATIO) & (ratio[index] < _NEAR_PLANAR_RATIO)]
        if near.numel():
            flat = _homography_poses(points[near], normalized[near], mask[near], plane_target[near])
            other, other_cost = _refine_poses(camera, flat, points[near], pixels[near], mask[near], refine_iterations)
            at = torch.searchsorted(index, near)
            better = other_cost < cost[at]
            refined[at[better]], cost[at[better]] = other[better], other_cost[better]
        cam_target[index] = refined.to(torch.float64)
        rms_px[index] = (cost / count[index].to(cost.dtype)).sqrt().to(torch.float64)
    ok = solvable & torch.isfinite(rms_px) & (rms_px <= max_rms_px) & torch.isfinite(cam_target).flatten(-2).all(-1)
    return cam_target, ok, rms_px
