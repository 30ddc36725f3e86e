r"""Least-squares splines through sampled data: the initialisation calibration starts from.

:func:`fit_pose_spline` finds control poses minimising

.. math:: \sum_i w_p^2 \,|p_i - p(t_i)|^2 + w_R^2\, |\log(R(t_i)^\top R_i)|^2

over samples :math:`(t_i, R_i, p_i)` by Levenberg-Marquardt on the left increments of the control
poses. The Jacobian of each sample touches only ``order`` consecutive control poses, so the normal
equations are block-banded and solved in :math:`O(K)` (:mod:`torchspline.solvers.banded`); the
per-sample Jacobians come from reverse-mode autodiff through the same kernel that evaluates splines.
Every step is taken on increments around the current poses, so trajectories that turn many times fit
as well as short ones. :func:`fit_rd_spline` is the linear Euclidean counterpart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from . import _kernels
from ._rowwise import rowwise_jacobian
from ._validation import check_positive, check_shape
from .basis import basis_polynomials, blending_rows
from .errors import ShapeError, TimeRangeError, TorchsplineError
from .lie import exp_so3, log_so3, pose_from_parts, right_jacobian_inverse_so3
from .records import present_but_not_finite
from .solvers.banded import (
    BlockBandedMatrix,
    SegmentBins,
    across_sequences,
    block_banded_cholesky,
    block_banded_solve,
    solve_positive_definite_ex,
)
from .spline import RdSpline, RelativeLinearisation, SE3Spline, SplitSpline

__all__ = ["fit_pose_spline", "fit_rd_spline", "PoseFitReport"]

# Samples per linearisation chunk of fit_pose_spline, for the whole batch, but at least
# _MIN_CHUNK_SAMPLES of each sequence: the reverse pass's working memory follows the chunk. On a
# simulated 600 s mocap recording (60,000 poses, 2-core VM) the fit took 982 MB of peak memory more
# than its inputs with every sample in one pass, 295 MB in chunks, and 4.0 -> 3.6 s (the same fit).
_CHUNK_ROWS = 8192
_MIN_CHUNK_SAMPLES = 1024


@dataclass
class PoseFitReport:
    """How :func:`fit_pose_spline` went.

    Attributes:
        cost: weighted sum of squared residuals per iteration, ``(iterations + 1, *batch)``.
        converged: per batch element, whether the relative cost decrease or the step fell below its tolerance.
        rms_translation: RMS position residual (m) at the end, ``batch``.
        rms_rotation: RMS rotation residual (rad) at the end, ``batch``.
    """

    cost: torch.Tensor
    converged: torch.Tensor
    rms_translation: torch.Tensor
    rms_rotation: torch.Tensor


def _times_seconds(t: torch.Tensor, dims: tuple[str, ...], valid: torch.Tensor | None = None) -> torch.Tensor:
    """Float64 seconds from float64 seconds or int64 nanoseconds of shape ``dims``; only the entries
    where ``valid`` holds (default all) must be finite."""
    check_shape(t, "t", dims, floating=False)
    if t.dtype == torch.int64:
        return t.to(torch.float64) * 1e-9
    if t.dtype != torch.float64:
        raise ShapeError(f"t must be float64 seconds or int64 nanoseconds, got dtype {t.dtype}")
    bad = ~torch.isfinite(t) if valid is None else valid & ~torch.isfinite(t)
    if bad.any():
        raise TimeRangeError(f"sample times must be finite, got t = {t[bad][0].item()}")
    return t


def _knot_layout(t: torch.Tensor, dt: float, t0: float | None, num_knots: int | None, order: int) -> tuple[float, int]:
    # Checked before dividing by it: dt = 0 had raised ZeroDivisionError, a NaN ValueError from math.ceil.
    dt = check_positive(dt, "dt", " of seconds", ShapeError)
    start = float(t.min()) if t0 is None else float(t0)
    if num_knots is None:
        span = (float(t.max()) - start) / dt
        num_knots = max(order, math.ceil(span - 1e-9) + order - 1)
    return start, num_knots


def _initial_references(
    t: torch.Tensor, valid: torch.Tensor, poses: torch.Tensor, t0: float, dt: float, num_knots: int, order: int
) -> torch.Tensor:
    """Starting control poses ``(*batch, K, 4, 4)`` from samples at times ``t`` and mask ``valid``
    ``(*batch, M)``, poses ``(*batch, M, 4, 4)``."""
    # Control pose k weighs most at t0 + (k + 1 - order / 2) dt: start it at the nearest valid sample.
    sorted_t, order_idx = torch.where(valid, t, math.inf).sort(-1)  # the masked samples last
    count = valid.sum(-1, keepdim=True)
    centres = t0 + (torch.arange(num_knots, dtype=torch.float64, device=t.device) + 1 - order / 2) * dt
    centres = centres.expand(*t.shape[:-1], num_knots).contiguous()
    # right is 1 for a single sample: clamped to M - 1, the left sample's pose again, never taken.
    right = torch.minimum(torch.searchsorted(sorted_t, centres).clamp_min(1), (count - 1).clamp_min(1)).clamp_max(t.shape[-1] - 1)
    left = (right - 1).clamp_min(0)
    gap_left = centres - sorted_t.gather(-1, left)
    gap_right = sorted_t.gather(-1, right) - centres
    pose_left = poses.gather(-3, order_idx.gather(-1, left)[..., None, None].expand(*left.shape, 4, 4))
    pose_right = poses.gather(-3, order_idx.gather(-1, right)[..., None, None].expand(*right.shape, 4, 4))
    start = torch.where(((gap_left.abs() <= gap_right.abs()) | (count == 1))[..., None, None], pose_left, pose_right)
    # Between two samples more than a knot interval apart (a mocap dropout), the knots that no sample
    # pins down keep their start: interpolated along the geodesic between the two, not a step from one
    # to the other mid-gap, which had left a spike of angular velocity there (9 rad/s in a 3 s gap of
    # a body turning at 1.6 rad/s at most) that the IMU initialisation then correlated against.
    within = (gap_left > 0) & (gap_right > 0) & (gap_left + gap_right > dt) & (count > 1)
    fraction = (gap_left / (gap_left + gap_right).clamp_min(1e-300)).clamp(0.0, 1.0).to(poses.dtype)
    turn = log_so3(pose_left[..., :3, :3].mT @ pose_right[..., :3, :3]) * fraction.unsqueeze(-1)
    rotation = pose_left[..., :3, :3] @ exp_so3(turn)
    position = pose_left[..., :3, 3] + fraction.unsqueeze(-1) * (pose_right[..., :3, 3] - pose_left[..., :3, 3])
    return torch.where(within[..., None, None], pose_from_parts(rotation, position), start)


def _pose_residuals(
    rotation: torch.Tensor, position: torch.Tensor, measured_rotation: torch.Tensor, measured_position: torch.Tensor
) -> torch.Tensor:
    """:func:`fit_pose_spline`'s unweighted residuals ``[p_m - p, log(R^T R_m)]`` ``(..., M, 6)`` of poses
    (rotation ``(..., M, 3, 3)``, position ``(..., M, 3)``) against the measured ones."""
    return torch.cat([measured_position - position, log_so3(rotation.mT @ measured_rotation)], dim=-1)


def _pose_rows_closed_form(
    spline: SE3Spline,
    t: torch.Tensor,
    measured_rotation: torch.Tensor,
    measured_position: torch.Tensor,
    linearisation: RelativeLinearisation,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_pose_residuals` at times ``t`` ``(..., M)`` against ``measured_rotation`` ``(..., M, 3, 3)``
    and ``measured_position`` ``(..., M, 3)``, and their Jacobians ``(..., M, 6, 6 N)`` in the increments of the ``N`` control poses
    each sample reads, in closed form (:meth:`~torchspline.SE3Spline.local_jacobians`): with
    ``R = R_0 exp(e)``, ``log(exp(-e) exp(r_0))`` moves by ``-J_l^-1(r_0) e = -J_r^-1(-r_0) e``."""
    with torch.no_grad():
        _, rotation, value, d_local, _ = spline.local_jacobians(t, 0, linearisation)
    r = _pose_residuals(rotation, value[..., 3:6], measured_rotation, measured_position)
    return r, torch.cat([-d_local[..., 3:6, :], -right_jacobian_inverse_so3(-r[..., 3:]) @ d_local[..., :3, :]], dim=-2)


def _pose_rows_reverse_mode(
    spline: SE3Spline | SplitSpline,
    t: torch.Tensor,
    measured_rotation: torch.Tensor,
    measured_position: torch.Tensor,
    linearisation: RelativeLinearisation,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_pose_rows_closed_form` for any Lie spline, by reverse mode through
    :meth:`~torchspline.SE3Spline.evaluate_local` (the way for :class:`~torchspline.SplitSpline`)."""
    with torch.enable_grad():
        delta = torch.zeros(*t.shape, spline.order, 6, dtype=measured_position.dtype, device=measured_position.device, requires_grad=True)
        # Each sample sees its own `order` control poses moved by its own rows of `delta`, so that
        # reverse mode gives every sample's Jacobian blocks at once.
        pose = spline.evaluate_local(t, delta, derivatives=0, linearisation=linearisation)[0].pose
        r = _pose_residuals(pose[..., :3, :3], pose[..., :3, 3], measured_rotation, measured_position)
        jac = rowwise_jacobian(r, [delta])[0].flatten(-2)  # (..., M, 6, 6N)
    return r.detach(), jac


def fit_pose_spline(
    t: torch.Tensor,
    poses: torch.Tensor,
    dt: float,
    *,
    mask: torch.Tensor | None = None,
    spline_type: type[SE3Spline] | type[SplitSpline] = SE3Spline,
    t0: float | None = None,
    num_knots: int | None = None,
    order: int = 4,
    rotation_weight: float = 1.0,
    translation_weight: float = 1.0,
    max_iterations: int = 30,
    tolerance: float = 1e-10,
    step_tolerance: float = 1e-12,
) -> tuple[SE3Spline | SplitSpline, PoseFitReport]:
    """Fit a pose spline to sampled poses by least squares.

    Args:
        t: sample times, ``(M,)`` shared by the batch or ``(..., M)`` one row per batch element,
            float64 seconds (or int64 nanoseconds, converted to seconds; pass times relative to a start
            so that float64 keeps nanoseconds).
        poses: sampled ``T_world_body``, ``(..., M, 4, 4)``; leading dims are fitted as a batch.
        dt: knot spacing in seconds.
        mask: ``(M,)`` or ``(..., M)`` bool, True for the samples to fit (default: all). Batch elements
            with fewer samples are padded to ``M`` and the padding masked out; masked times and poses
            are never read. Every batch element shares the knots (``t0``, ``num_knots``), so an element
            whose samples end early leaves its last control poses unreached: they keep their start,
            the pose of its nearest sample, and do not change the fit of the others.
        spline_type: :class:`~torchspline.SE3Spline` or :class:`~torchspline.SplitSpline`.
        t0: spline start time (default: the first sample time).
        num_knots: number of control poses (default: just enough to cover the last sample).
        order: spline order.
        rotation_weight: weight of rotation residuals (1/rad).
        translation_weight: weight of position residuals (1/m).
        max_iterations: Levenberg-Marquardt iterations at most.
        tolerance: a batch element stops when the relative cost decrease of an accepted step is below this.
        step_tolerance: or when no increment of an accepted step exceeds this times the element's
            parameter scale (the largest of 1 and its control poses' positions, in metres), as in
            :func:`~torchspline.solvers.levenberg_marquardt`: on exact samples the cost ends at the
            level of float rounding, where steps that round it down by a few percent would go on to
            ``max_iterations``.

    Returns:
        The fitted spline (its ``control_tangent`` zero) and a :class:`PoseFitReport`.

    Raises:
        ShapeError: bad shapes or dtypes, a ``dt`` that is not a positive number, or a batch element without samples.
        TimeRangeError: samples outside the spline given by ``t0`` and ``num_knots``.
        TorchsplineError: a pose that is not finite at a sample the mask keeps.

    Example:
        >>> from torchspline.lie import exp_se3
        >>> t = torch.linspace(0, 1, 50, dtype=torch.float64)
        >>> poses = exp_se3(torch.stack([t, t.sin(), 0 * t, 0 * t, 0 * t, 2 * t], -1))
        >>> spline, report = fit_pose_spline(t, poses, dt=0.1)
        >>> bool(report.rms_translation < 1e-3), spline.num_knots
        (True, 13)
    """
    sizes = check_shape(poses, "poses", ("...", "M", 4, 4))
    batch = tuple(poses.shape[:-3])
    for name, value in (("t", t), ("mask", mask)):
        if value is None:
            continue
        shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
        if shape not in ((sizes["M"],), (*batch, sizes["M"])):
            raise ShapeError(
                f"{name} must have shape (M,) or (..., M) with M = {sizes['M']} and ... = {batch} (those of poses), got {shape}"
            )
    if mask is not None and mask.dtype != torch.bool:
        raise ShapeError(f"mask must be a bool tensor, got dtype {mask.dtype}")
    valid = torch.ones(sizes["M"], dtype=torch.bool, device=poses.device) if mask is None else mask
    t = _times_seconds(t, ("...", "M"), valid)
    # A NaN pose had ended the fit unconverged at a NaN RMS, or, seeding a knot, in a LinAlgError for the
    # whole batch.
    bad = present_but_not_finite(valid, poses.flatten(-2))
    if bad.numel():
        where = f"batch element {tuple(bad[0, :-1].tolist())}, sample {int(bad[0, -1])}" if batch else f"sample {int(bad[0, -1])}"
        raise TorchsplineError(
            f"expected finite poses wherever the mask keeps a sample, got {bad.shape[0]} that are not (the first: {where})"
        )
    t, valid = t.expand(*batch, sizes["M"]), valid.expand(*batch, sizes["M"])
    count = valid.sum(-1)
    if bool((count == 0).any()):
        raise ShapeError("mask must keep at least one sample of every batch element, got a batch element without any")
    # Masked samples take a valid one's time and pose, which their zero weight then ignores.
    first = valid.to(torch.int64).argmax(-1, keepdim=True)
    t = torch.where(valid, t, t.gather(-1, first))
    poses = torch.where(valid[..., None, None], poses, poses.gather(-3, first[..., None, None].expand(*batch, 1, 4, 4)))
    t0, num_knots = _knot_layout(t, dt, t0, num_knots, order)
    reference = _initial_references(t, valid, poses, t0, dt, num_knots, order)
    spline = spline_type(reference, dt, t0, order)
    measured_rotation, measured_position = poses[..., :3, :3], poses[..., :3, 3]
    weights = torch.tensor([translation_weight] * 3 + [rotation_weight] * 3, dtype=poses.dtype, device=poses.device)
    row_weights = weights * valid.unsqueeze(-1).to(poses.dtype)  # (..., M, 6)
    segment = _kernels.locate(spline.normalised_time(t), spline.num_segments)[0]  # (..., M): fixed, the knots do not move
    # The samples linearised in chunks (_CHUNK_ROWS), the bins of each built once.
    chunk = max(_MIN_CHUNK_SAMPLES, _CHUNK_ROWS // max(math.prod(batch), 1))
    chunks = [slice(i, i + chunk) for i in range(0, t.shape[-1], chunk)]
    bins = [SegmentBins(across_sequences(segment[..., rows], batch, num_knots), math.prod(batch) * num_knots) for rows in chunks]

    def residuals(pose: torch.Tensor) -> torch.Tensor:
        return _pose_residuals(pose[..., :3, :3], pose[..., :3, 3], measured_rotation, measured_position) * row_weights

    def linearised(rows: slice, linearisation: RelativeLinearisation) -> tuple[torch.Tensor, torch.Tensor]:
        pose_rows = _pose_rows_closed_form if isinstance(spline, SE3Spline) else _pose_rows_reverse_mode
        r, jac = pose_rows(spline, t[..., rows], measured_rotation[..., rows, :, :], measured_position[..., rows, :], linearisation)
        weight = row_weights[..., rows, :]
        return r * weight, jac * weight.unsqueeze(-1)

    @torch.no_grad()
    def cost_of(reference_full: torch.Tensor) -> torch.Tensor:
        return residuals(spline_type(reference_full, dt, t0, order).evaluate(t, 0).pose).square().sum((-1, -2))

    costs = [cost_of(spline.reference_poses)]
    damping = torch.full(batch, 1e-4, dtype=poses.dtype, device=poses.device)
    converged = torch.zeros(batch, dtype=torch.bool, device=poses.device)
    for _ in range(max_iterations):
        # A converged batch element keeps its poses, as it would alone (the loop stops there).
        active = ~converged
        reference_full = spline.reference_poses
        with torch.no_grad():
            linearisation = spline.relative_linearisation()
        normal = BlockBandedMatrix.zeros(tuple(batch), num_knots, order, 6, dtype=poses.dtype, device=poses.device)
        gradient = torch.zeros(math.prod(batch) * num_knots * 6, dtype=poses.dtype, device=poses.device)
        for rows, rows_bins in zip(chunks, bins):
            r, jac = linearised(rows, linearisation)
            rows_bins.accumulate(normal, gradient, jac.reshape(-1, 6, 6 * order), r.reshape(-1, 6))
        gradient = gradient.reshape(*batch, num_knots, 6)
        diag = normal.diagonal().clone()
        floor = 1e-9 * diag.amax(dim=(-1, -2), keepdim=True).clamp_min(1e-12)
        # Each element retries with its own damping until its step lowers its cost (or the damping passes
        # 1e8), as it would alone: the loop had ended at the first element's success, holding the others
        # back an iteration each time (a capped fit 10.35 in a batch, 10.23 alone).
        better = torch.zeros_like(active)
        committed, accepted_cost = reference_full.clone(), costs[-1].clone()
        accepted_step = torch.zeros_like(gradient)
        pending = active.clone()
        while bool(pending.any()):
            trial = BlockBandedMatrix(normal.band.clone())
            trial.add_diagonal(damping[..., None, None] * diag + floor)
            step, solved = solve_positive_definite_ex(trial, gradient)
            step = -step
            candidate = pose_from_parts(*spline_type.apply_increments(step, reference_full))
            new_cost = cost_of(candidate)
            ok = pending & solved & torch.isfinite(new_cost) & (new_cost <= costs[-1])
            committed = torch.where(ok[..., None, None, None], candidate, committed)
            accepted_cost = torch.where(ok, new_cost, accepted_cost)
            accepted_step = torch.where(ok[..., None, None], step, accepted_step)
            better = better | ok
            failed = pending & ~ok
            damping = torch.where(failed, damping * 10, damping)
            pending = failed & (damping <= 1e8)
        with torch.no_grad():
            spline.reference_poses.copy_(committed)
        decrease = (costs[-1] - accepted_cost) / costs[-1].clamp_min(torch.finfo(poses.dtype).tiny)
        step_max = accepted_step.abs().flatten(len(batch)).amax(-1)
        scale = reference_full[..., :3, 3].abs().flatten(len(batch)).amax(-1).clamp_min(1.0)
        small_step = step_max <= step_tolerance * scale
        converged = converged | (better & ((decrease < tolerance) | small_step)) | (accepted_cost == 0)
        damping = torch.where(better, damping * 0.3, damping).clamp(1e-12, 1e12)
        costs.append(accepted_cost)
        if bool(converged.all()):
            break
    with torch.no_grad():
        final = residuals(spline.evaluate(t, 0).pose) / weights
    report = PoseFitReport(
        cost=torch.stack(costs),
        converged=converged,
        rms_translation=(final[..., :3].square().sum((-1, -2)) / count).sqrt(),
        rms_rotation=(final[..., 3:].square().sum((-1, -2)) / count).sqrt(),
    )
    return spline, report


def fit_rd_spline(
    t: torch.Tensor,
    values: torch.Tensor,
    dt: float,
    *,
    t0: float | None = None,
    num_knots: int | None = None,
    order: int = 4,
    ridge: float = 1e-12,
) -> RdSpline:
    """Fit a Euclidean spline to sampled values by linear least squares.

    Args:
        t: sample times, ``(M,)``, float64 seconds or int64 nanoseconds.
        values: ``(..., M, D)``.
        dt: knot spacing in seconds.
        t0: spline start (default: the first sample time).
        num_knots: number of control points (default: just enough to cover the last sample).
        order: spline order.
        ridge: damping relative to the largest diagonal entry that keeps the factorisation finite
            where samples barely reach a control point (at least 64 of the dtype's epsilons, 7.6e-6 in
            float32); iterative refinement removes its bias wherever the data determine the control
            points, and unreached control points stay at zero.

    Returns:
        The fitted :class:`~torchspline.RdSpline`.

    Raises:
        ShapeError: bad shapes or dtypes, no samples, or a ``dt`` that is not a positive number.

    Example:
        >>> t = torch.linspace(0, 2, 40, dtype=torch.float64)
        >>> spline = fit_rd_spline(t, torch.stack([t**3, 1 - t], -1), dt=0.5)
        >>> bool((spline.evaluate(t).value[:, 0] - t**3).abs().max() < 1e-6)
        True
    """
    t = _times_seconds(t, ("M",))
    check_shape(t, "t", ("M",), minimum={"M": 1}, floating=False)  # no samples had raised torch's RuntimeError from t.min()
    sizes = check_shape(values, "values", ("...", "M", "D"))
    if sizes["M"] != t.shape[0]:
        raise ShapeError(f"values must have shape (..., M, D) with M = {t.shape[0]} (the length of t), got {tuple(values.shape)}")
    t0, num_knots = _knot_layout(t, dt, t0, num_knots, order)
    dim = sizes["D"]
    spline = RdSpline(torch.zeros(*values.shape[:-2], num_knots, dim, dtype=values.dtype, device=values.device), dt, t0, order)
    segment, u = _kernels.locate(spline.normalised_time(t), spline.num_segments)
    weights = torch.stack(basis_polynomials(u.to(values.dtype), blending_rows(order, False), 0, first=0), -1)  # (M, N)
    eye = torch.eye(dim, dtype=values.dtype, device=values.device)
    local = torch.kron(weights.unsqueeze(-1) * weights.unsqueeze(-2), eye)  # (M, N D, N D)
    batch = tuple(values.shape[:-2])
    normal = BlockBandedMatrix.zeros(batch, num_knots, order, dim, dtype=values.dtype, device=values.device)
    normal.add_local(segment.expand(*batch, -1), local.expand(*batch, *local.shape))
    rhs = torch.zeros(*batch, num_knots, dim, dtype=values.dtype, device=values.device)
    index = segment.unsqueeze(-1) + torch.arange(order, device=segment.device)  # (M, N)
    contributions = weights.unsqueeze(-1) * values.unsqueeze(-2)  # (..., M, N, D)
    rhs.index_add_(-2, index.flatten(), contributions.flatten(-3, -2))
    damped = BlockBandedMatrix(normal.band.clone())
    # At least 64 of the dtype's epsilons: float32's rounding outweighs 1e-12, and a float32 fit whose
    # samples leave some control points undetermined (11 samples, 13 knots) failed its factorisation.
    ridge = max(ridge, 64 * torch.finfo(values.dtype).eps)
    damped.add_diagonal(ridge * normal.diagonal().amax().clamp_min(1e-12))
    factor = block_banded_cholesky(damped)
    solution = block_banded_solve(factor, rhs)
    for _ in range(5):  # iterative refinement towards the undamped least-squares solution
        solution = solution + block_banded_solve(factor, rhs - normal.matvec(solution))
    with torch.no_grad():
        spline.control_points.copy_(solution)
    return spline
