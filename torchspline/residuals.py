r"""Whitened residual vectors, robust kernels and the Spline Fusion objective (eq. 9).

Every residual module returns per-measurement residual vectors — ``(..., 2)`` reprojection,
``(..., 3)`` gyroscope and accelerometer — in units of their noise sigma, so that a least-squares
solver can use them directly. A robust kernel :math:`\rho` rescales each vector by
:math:`\sqrt{\rho(s)/s}`, :math:`s = |r|^2`, so the sum of squares of what is returned is the robust
cost :math:`\sum \rho(s)`. Masked-out measurements come back as zero vectors (and, with
``reduction``, do not count).

``reduction="none"`` returns the vectors, ``"sum"`` the sum of their squares, ``"mean"`` that sum over
the number of valid measurements.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
from torch import nn

from . import _native
from ._term_linearisation import ClosedFormTerm, LandmarkLinearisation, TermLinearisation
from ._validation import broadcast_shapes, check_positive, check_shape
from .camera import CameraModel
from .errors import ShapeError, TorchsplineError
from .imu import ImuModel
from .lie import inverse_se3, log_so3, right_jacobian_inverse_so3
from .records import FeatureTracks, ImuMeasurements, TargetObservations
from .rig import CameraRig, RowTime
from .spline import SE3Spline, SplitSpline

__all__ = [
    "RobustKernel",
    "Huber",
    "Cauchy",
    "ImuResidual",
    "ImuResiduals",
    "ReprojectionResidual",
    "InverseDepthReprojectionResidual",
    "SplineFusionObjective",
    "imu_term",
    "bias_prior_terms",
    "target_term",
    "pose_residuals",
    "pose_rows",
    "pose_term",
    "reduce_residuals",
]

Reduction = Literal["none", "sum", "mean"]

# The pose part [e, position] of the solvers' flattened spline outputs (torchspline._term_linearisation).
_POSE_OUTPUTS = (0, 1, 2, 3, 4, 5)


class RobustKernel:
    """A robust cost :math:`\\rho(s)` of the squared norm :math:`s` of a whitened residual."""

    def rho(self, s: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def scale(self, residual: torch.Tensor) -> torch.Tensor:
        """``residual * sqrt(rho(s) / s)`` for ``(..., d)`` residuals (1 where ``s`` is 0)."""
        return residual * self._factor(residual.square().sum(-1, keepdim=True))

    def _factor(self, s: torch.Tensor) -> torch.Tensor:
        """``sqrt(rho(s) / s)`` of squared norms ``s``, 1 where ``s`` is 0."""
        positive = s > torch.finfo(s.dtype).tiny
        safe = torch.where(positive, s, torch.ones_like(s))
        return torch.where(positive, (self.rho(safe) / safe).clamp_min(0).sqrt(), torch.ones_like(s))

    def derivatives(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r""":math:`\rho'(s)` and :math:`\rho''(s)` of squared norms ``s`` ``(...)``, by forward mode through
        :meth:`rho` (one tangent direction, every entry its own); kernels may give them in closed form."""

        def first(x: torch.Tensor) -> torch.Tensor:
            return torch.func.jvp(self.rho, (x,), (torch.ones_like(x),))[1]

        return torch.func.jvp(first, (s,), (torch.ones_like(s),))

    def linearised(self, residual: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r"""The Gauss-Newton linearisation of the robust cost :math:`\rho(|r|^2)` at ``residual`` ``(..., d)``:
        a residual :math:`\tilde r` ``(..., d)`` and a matrix :math:`M` ``(..., d, d)`` such that the rows
        :math:`\tilde r`, :math:`M J` give the cost's exact gradient, :math:`2 \rho' J^\top r`, and its
        curvature in :math:`r` where that is positive: Triggs' correction, as Ceres applies it
        (Triggs et al., "Bundle adjustment - a modern synthesis", 2000, sec. 4.3).

        With :math:`s = |r|^2` and :math:`\alpha` the smaller root of
        :math:`\alpha^2 / 2 - \alpha = s \rho'' / \rho'`: :math:`\tilde r = \sqrt{\rho'}\, r / (1 - \alpha)` and
        :math:`M = \sqrt{\rho'}\, (I - \alpha\, r r^\top / s)`, so that
        :math:`M^\top M = \rho' I + 2 \rho'' r r^\top`. Where :math:`\rho'' \le 0` (Huber and Cauchy
        everywhere) :math:`\alpha = 0`: the residual and its Jacobian weighted by :math:`\sqrt{\rho'}`,
        iteratively reweighted least squares. This is not the Jacobian of :meth:`scale`, whose
        Gauss-Newton matrix has twice the Huber cost's curvature across an outlier's residual: on EuRoC
        imu_april's corners as tracks, outliers not yet gated, the first solve of ``torchspline fuse``
        took 15 iterations with that matrix and takes 4 with this one, to the same cost
        (docs/benchmarks.md). The solvers' forward mode through a term (no closed form) still
        differentiates :meth:`scale`; both give the same gradient, so the same minimum."""
        s = residual.square().sum(-1, keepdim=True)
        rho1, rho2 = self.derivatives(s)
        root = rho1.clamp_min(0).sqrt()
        positive = (rho2 > 0) & (s > 0) & (rho1 > 0)
        safe1, safe_s = torch.where(positive, rho1, torch.ones_like(s)), torch.where(positive, s, torch.ones_like(s))
        alpha = torch.where(positive, 1 - (1 + 2 * safe_s * rho2 / safe1).sqrt(), torch.zeros_like(s))
        eye = torch.eye(residual.shape[-1], dtype=residual.dtype, device=residual.device)
        outer = residual.unsqueeze(-1) * residual.unsqueeze(-2) / safe_s.unsqueeze(-1)
        return residual * (root / (1 - alpha)), root.unsqueeze(-1) * (eye - alpha.unsqueeze(-1) * outer)


class Huber(RobustKernel):
    """Quadratic up to ``delta`` sigmas, linear beyond: :math:`\\rho = s` or :math:`2\\delta\\sqrt s - \\delta^2`."""

    def __init__(self, delta: float = 1.345) -> None:
        self.delta = check_positive(delta, "Huber delta", "", TorchsplineError)

    def rho(self, s: torch.Tensor) -> torch.Tensor:
        d = self.delta
        return torch.where(s <= d * d, s, 2 * d * s.clamp_min(d * d).sqrt() - d * d)

    def derivatives(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r""":math:`(1, 0)` up to :math:`\delta^2`, :math:`(\delta / \sqrt s, -\delta / (2 s^{3/2}))` beyond."""
        d = self.delta
        outer = s > d * d
        safe = torch.where(outer, s, torch.full_like(s, d * d))
        root = safe.sqrt()
        return torch.where(outer, d / root, torch.ones_like(s)), torch.where(outer, -0.5 * d / (safe * root), torch.zeros_like(s))


class Cauchy(RobustKernel):
    """:math:`\\rho = c^2 \\log(1 + s / c^2)`."""

    def __init__(self, c: float = 2.3849) -> None:
        self.c = check_positive(c, "Cauchy scale", "", TorchsplineError)

    def rho(self, s: torch.Tensor) -> torch.Tensor:
        c2 = self.c * self.c
        return c2 * torch.log1p(s / c2)

    def derivatives(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r""":math:`(1 / (1 + s / c^2), -1 / (c^2 (1 + s / c^2)^2))`."""
        c2 = self.c * self.c
        first = 1.0 / (1.0 + s / c2)
        return first, -first * first / c2


def reduce_residuals(residual: torch.Tensor, mask: torch.Tensor | None, reduction: Reduction) -> torch.Tensor:
    """Zero masked-out residual vectors ``(..., d)`` and apply the reduction."""
    if mask is not None:
        residual = torch.where(mask.unsqueeze(-1), residual, torch.zeros_like(residual))
    if reduction == "none":
        return residual
    total = residual.square().sum()
    if reduction == "sum":
        return total
    if reduction == "mean":
        count = residual[..., 0].numel() if mask is None else int(mask.expand(residual.shape[:-1]).sum())
        return total / max(count, 1)
    raise ValueError(f"reduction must be 'none', 'sum' or 'mean', got {reduction!r}")


def _robust(residual: torch.Tensor, kernel: RobustKernel | None) -> torch.Tensor:
    return residual if kernel is None else kernel.scale(residual)


class ImuResiduals(NamedTuple):
    """Whitened IMU residuals: ``gyroscope`` and ``accelerometer`` ``(..., M, 3)`` (or scalars after a
    reduction), and the biases' random-walk prior ``bias_prior`` ``(..., Q, 3)``."""

    gyroscope: torch.Tensor
    accelerometer: torch.Tensor
    bias_prior: torch.Tensor


class ImuResidual(nn.Module):
    """Gyroscope and accelerometer residuals of an :class:`~torchspline.imu.ImuModel` (Spline Fusion eq. 8).

    Args:
        imu: the IMU model (its parameters are this module's).
        kernel: robust kernel applied per 3-vector, or None.
        reduction: ``"none"``, ``"sum"`` or ``"mean"``.
    """

    def __init__(self, imu: ImuModel, *, kernel: RobustKernel | None = None, reduction: Reduction = "none") -> None:
        super().__init__()
        self.imu = imu
        self.kernel = kernel
        self.reduction = reduction

    def forward(self, trajectory: SE3Spline | SplitSpline, data: ImuMeasurements) -> ImuResiduals:
        """Residuals of ``data`` against ``trajectory`` (``T_world_body`` in spline time). Samples masked
        out give zero vectors and zero gradients, whatever they hold and wherever their times lie."""
        data = self._usable(trajectory, data)
        gyro, accel = self.imu.residuals(trajectory, data.t_s, data.gyroscope, data.accelerometer)
        gyro_prior, accel_prior = self.imu.bias_prior_residuals()
        prior = torch.cat([gyro_prior, accel_prior], dim=-2)
        gyro = reduce_residuals(_robust(gyro, self.kernel), data.mask, self.reduction)
        accel = reduce_residuals(_robust(accel, self.kernel), data.mask, self.reduction)
        return ImuResiduals(gyro, accel, reduce_residuals(prior, None, self.reduction))

    def linearised(self, trajectory: SE3Spline | SplitSpline, data: ImuMeasurements) -> TermLinearisation | None:
        """:meth:`forward`'s gyroscope and accelerometer residuals as one ``(..., M, 6)`` tensor with
        their Jacobians in closed form (:meth:`~torchspline.imu.ImuModel.linearised_residuals`); None
        with a robust kernel or a reduction, or where the IMU model has no closed form."""
        if self.kernel is not None or self.reduction != "none":
            return None
        data = self._usable(trajectory, data)
        found = self.imu.linearised_residuals(trajectory, data.t_s, data.gyroscope, data.accelerometer)
        return found if found is None or data.mask is None else found.masked(data.mask)

    def _usable(self, trajectory: SE3Spline | SplitSpline, data: ImuMeasurements) -> ImuMeasurements:
        """``data`` with its masked-out samples' non-finite readings zeroed and their times at the
        trajectory's start in IMU time (inside every sequence's range), so that they are evaluated
        without error and stay finite through a kernel; their rows are zeroed afterwards."""
        if data.mask is None:
            return data
        return data.finite_where_masked(trajectory.time_range[0] + self.imu.timeshift.detach().unsqueeze(-1))


def imu_term(data: ImuMeasurements) -> ClosedFormTerm:
    """The solver term (:mod:`torchspline.solvers.lm`) of the gyroscope and accelerometer residuals of
    ``data``, for an objective whose ``imu`` is an :class:`ImuResidual`; linearised in closed form
    where :meth:`ImuResidual.linearised` has one.

    The biases' random-walk prior (of a :class:`~torchspline.SplineBias`), which :class:`ImuResidual`
    returns as ``bias_prior``, is not among its rows: add :func:`bias_prior_terms` for the objective
    that :class:`SplineFusionObjective` gives LBFGS.
    """

    def residuals(objective: nn.Module, trajectory) -> torch.Tensor:
        return torch.cat(objective.imu(trajectory, data)[:2], -1)

    def linearise(objective: nn.Module, trajectory) -> TermLinearisation | None:
        return objective.imu.linearised(trajectory, data)

    return ClosedFormTerm(residuals, linearise)


def bias_prior_terms() -> list[ClosedFormTerm]:
    """The solver terms of the gyroscope's and the accelerometer's random-walk priors (one each, rows
    ``(..., Q, 3)``, none for a constant bias), for an objective whose ``imu`` is an :class:`ImuResidual`,
    whitened by its noise's random-walk densities and linearised in closed form
    (:meth:`~torchspline.SplineBias.random_walk_linearisation`). With :func:`imu_term` they make the
    Levenberg-Marquardt cost the one :class:`SplineFusionObjective` gives LBFGS."""

    def prior(name: str, density: str) -> ClosedFormTerm:
        def residuals(objective: nn.Module, trajectory) -> torch.Tensor:
            imu = objective.imu.imu
            return getattr(imu, name).random_walk_residuals(getattr(imu.noise, density))

        def linearise(objective: nn.Module, trajectory) -> TermLinearisation:
            imu = objective.imu.imu
            return getattr(imu, name).random_walk_linearisation(getattr(imu.noise, density))

        return ClosedFormTerm(residuals, linearise)

    return [prior("gyroscope_bias", "gyroscope_random_walk"), prior("accelerometer_bias", "accelerometer_random_walk")]


def pose_residuals(pose: torch.Tensor, measured: torch.Tensor, position_sigma_m: float, rotation_sigma_rad: float) -> torch.Tensor:
    """Whitened residuals of poses ``T_world_body`` ``(..., M, 4, 4)`` against measured ones (motion
    capture, ``(..., M, 4, 4)``): ``[(p - p_m) / sigma_p, log(R_m^T R) / sigma_r]``, ``(..., M, 6)``
    (metres and radians over their sigmas; the rotation error in the body frame)."""
    position = (pose[..., :3, 3] - measured[..., :3, 3]) / position_sigma_m
    rotation = log_so3(measured[..., :3, :3].mT @ pose[..., :3, :3]) / rotation_sigma_rad
    return torch.cat([position, rotation], -1)


def pose_rows(
    pose: torch.Tensor, measured: torch.Tensor, weight: torch.Tensor, sigmas: tuple[float, float], jacobians: bool
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """:func:`pose_residuals` times ``weight`` ``(..., M, 6)`` and, with ``jacobians``, their
    derivatives ``(..., M, 6, 6)`` in the spline outputs ``[e, p]``, from the spline's poses and the
    measured ones (``(..., M, 4, 4)`` each, the same shape; ``sigmas`` the position's and the
    rotation's): by the C loop where it applies (``_native.pose_residuals``; the torch code's some 70
    small operations per call took about a sixth of a single 10 s mocap fit).

    In the rotation error e (R = R_0 (I + [e]x)) and the position: log(R_m^T R_0 exp(e)) moves by
    J_r^-1(log(R_m^T R_0)) e."""
    native = _native.pose_residuals(pose, measured, weight, sigmas, jacobians)
    if native is not None:
        return native
    residual = pose_residuals(pose, measured, *sigmas)
    if not jacobians:
        return residual * weight, None
    rotation = right_jacobian_inverse_so3(residual[..., 3:] * sigmas[1]) / sigmas[1]
    position = torch.eye(3, dtype=residual.dtype, device=residual.device).expand_as(rotation) / sigmas[0]
    zeros = torch.zeros_like(rotation)
    d_outputs = torch.cat([torch.cat([zeros, position], -1), torch.cat([rotation, zeros], -1)], -2)
    return residual * weight, d_outputs * weight.unsqueeze(-1)


def pose_term(
    t_s: torch.Tensor,
    T_world_body: torch.Tensor,
    *,
    position_sigma_m: float,
    rotation_sigma_rad: float,
    weight: torch.Tensor | None = None,
) -> ClosedFormTerm:
    """The solver term (:mod:`torchspline.solvers.lm`) of measured poses: :func:`pose_residuals` of
    the trajectory at spline times ``t_s`` (``(M,)`` or ``(*B, M)``, float64 s) against
    ``T_world_body`` ``(*B, M, 4, 4)``, times ``weight`` (``(*B, M)`` or ``(*B, M, 6)``: a mask, or
    per-row factors; default 1), ``(*B, M, 6)``; linearised in closed form (:func:`pose_rows`). Rows
    weighted zero are zero whatever their measured pose holds (NaN where the tracking was lost).

    Raises:
        ShapeError: ``t_s`` not float64 or int64, or with ``M`` other than ``T_world_body``'s, or
            batch dims that do not broadcast; ``weight`` of another shape.

    Example:
        >>> from torchspline.lie import exp_se3
        >>> from torchspline.solvers import levenberg_marquardt
        >>> t = torch.linspace(0.0, 1.0, 21, dtype=torch.float64)
        >>> measured = exp_se3(torch.stack([t, 0 * t, 0 * t, 0 * t, 0 * t, 0.5 * t], -1))
        >>> objective = torch.nn.Module()
        >>> objective.trajectory = SE3Spline.from_poses(torch.eye(4, dtype=torch.float64).repeat(8, 1, 1), dt=0.2)
        >>> term = pose_term(t, measured, position_sigma_m=1e-3, rotation_sigma_rad=1e-3)
        >>> result = levenberg_marquardt(objective, objective.trajectory, [term])
        >>> bool(term(objective, objective.trajectory).abs().max() < 1e-3)
        True
    """
    sizes = check_shape(T_world_body, "T_world_body", ("...", "M", 4, 4))
    check_shape(t_s, "t_s", ("...", "M"), sizes=sizes, floating=False)
    if t_s.dtype not in (torch.float64, torch.int64):
        raise ShapeError(f"t_s must be float64 seconds or int64 nanoseconds, got dtype {t_s.dtype}")
    broadcast_shapes(t_s.shape, T_world_body.shape[:-2])
    sigmas = (
        check_positive(position_sigma_m, "position_sigma_m", " in metres", TorchsplineError),
        check_positive(rotation_sigma_rad, "rotation_sigma_rad", " in radians", TorchsplineError),
    )
    rows_shape = tuple(T_world_body.shape[:-2])
    if weight is None:
        weight = T_world_body.new_ones(*rows_shape, 6)
    elif tuple(weight.shape) == rows_shape:
        weight = weight.to(T_world_body.dtype).unsqueeze(-1)
    elif tuple(weight.shape) == (*rows_shape, 6):
        weight = weight.to(T_world_body.dtype)
    else:
        raise ShapeError(f"weight must have shape {rows_shape} or {(*rows_shape, 6)} (T_world_body's rows), got {tuple(weight.shape)}")
    # Rows weighted zero read the identity, not whatever they held (a NaN pose where mocap lost track).
    unused = weight.eq(0).all(-1)[..., None, None]
    T_world_body = torch.where(unused, torch.eye(4, dtype=T_world_body.dtype, device=T_world_body.device), T_world_body)

    def rows(trajectory, jacobians: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        pose = trajectory.evaluate(t_s, derivatives=0).pose
        shape = broadcast_shapes(pose.shape[:-2], T_world_body.shape[:-2])
        pose, measured = pose.expand(*shape, 4, 4), T_world_body.expand(*shape, 4, 4)
        return pose_rows(pose, measured, weight.expand(*shape, 6), sigmas, jacobians)

    def residuals(objective: nn.Module, trajectory) -> torch.Tensor:
        return rows(trajectory, False)[0]

    def linearise(objective: nn.Module, trajectory) -> TermLinearisation:
        residual, d_outputs = rows(trajectory, True)
        return TermLinearisation(residual, d_outputs, _POSE_OUTPUTS, [], [])

    return ClosedFormTerm(residuals, linearise)


class ReprojectionResidual(nn.Module):
    """Reprojection residuals of known target points seen by a (rolling-shutter) camera, in sigmas.

    Args:
        rig: the camera rig (intrinsics, ``T_cam_imu``, time shift, line delay).
        sigma_px: pixel noise (px).
        kernel: robust kernel per 2-vector, or None.
        reduction: ``"none"``, ``"sum"`` or ``"mean"``.
        row_time: ``"measured"`` or ``"exact"`` (:mod:`torchspline.rig`).
    """

    def __init__(
        self,
        rig: CameraRig,
        *,
        sigma_px: float = 1.0,
        kernel: RobustKernel | None = None,
        reduction: Reduction = "none",
        row_time: RowTime = "measured",
    ) -> None:
        super().__init__()
        self.rig = rig
        self.sigma_px = check_positive(sigma_px, "sigma_px", " of pixels", TorchsplineError)
        self.kernel = kernel
        self.reduction = reduction
        self.row_time = row_time

    def forward(self, trajectory: SE3Spline | SplitSpline, data: TargetObservations) -> torch.Tensor:
        """``(..., F, N, 2)`` residuals (predicted minus measured), or a scalar after a reduction.

        Observations that are masked out or behind the camera give zero vectors (and zero gradients,
        whatever a masked entry holds).
        """
        data = data.finite_where_masked()
        frames, points = data.pixels.shape[-3], data.pixels.shape[-2]
        if self.rig.is_global_shutter:  # one trajectory evaluation per frame
            pixels, mask = self.rig.project_frames(trajectory, data.t_cam_s, data.points_target)
        else:
            t_cam = data.t_cam_s.unsqueeze(-1).expand(*data.t_cam_s.shape, points).flatten(-2)
            pixels, valid, _ = self.rig.project(
                trajectory, t_cam, data.points_target.flatten(-3, -2), data.pixels[..., 1].flatten(-2), row_time=self.row_time
            )
            pixels, mask = pixels.unflatten(-2, (frames, points)), valid.unflatten(-1, (frames, points))
        residual = (pixels - data.pixels) / self.sigma_px
        if data.mask is not None:
            mask = mask & data.mask
        return reduce_residuals(_robust(residual, self.kernel), mask, self.reduction)

    def linearised(self, trajectory: SE3Spline | SplitSpline, data: TargetObservations) -> TermLinearisation | None:
        """:meth:`forward`'s residuals ``(..., F, N, 2)`` with their Jacobians in closed form
        (:meth:`~torchspline.rig.CameraRig.linearised_projection`; with a robust kernel, its Gauss-Newton
        linearisation :meth:`RobustKernel.linearised` in place of the scaled residual's); None with a
        reduction, with ``row_time="exact"`` or with estimated intrinsics (the solvers then use forward
        mode)."""
        if self.reduction != "none" or self.row_time != "measured":
            return None
        data = data.finite_where_masked()
        found = self.rig.linearised_projection(trajectory, data.t_cam_s, data.points_target, data.pixels[..., 1])
        if found is None:
            return None
        residual = (found.pixels - data.pixels) / self.sigma_px
        d_pose = found.d_pose / self.sigma_px
        parameters = [] if found.d_extrinsic is None else [(self.rig.cam_imu_tangent, found.d_extrinsic / self.sigma_px)]
        if self.kernel is not None:
            residual, scaling = self.kernel.linearised(residual)
            d_pose = scaling @ d_pose
            parameters = [(p, scaling @ j) for p, j in parameters]
        mask = found.valid if data.mask is None else found.valid & data.mask
        return TermLinearisation(residual, d_pose, _POSE_OUTPUTS, parameters, found.query_time).masked(mask)


def target_term(data: TargetObservations) -> ClosedFormTerm:
    """The solver term (:mod:`torchspline.solvers.lm`) of the reprojection residuals of ``data``, for an
    objective whose ``target`` is a :class:`ReprojectionResidual`; linearised in closed form where
    :meth:`ReprojectionResidual.linearised` has one."""

    def residuals(objective: nn.Module, trajectory) -> torch.Tensor:
        return objective.target(trajectory, data)

    def linearise(objective: nn.Module, trajectory) -> TermLinearisation | None:
        return objective.target.linearised(trajectory, data)

    return ClosedFormTerm(residuals, linearise)


class InverseDepthReprojectionResidual(nn.Module):
    r"""Reprojection residuals of unknown landmarks by inverse depth (Spline Fusion eq. 6).

    Landmark ``l`` is the ray of its reference pixel :math:`p_a` in the frame at :math:`t_a`, at inverse
    depth :math:`\rho_l` (parameter ``inverse_depth`` ``(..., L)``). Its image in the frame at
    :math:`t_b` is :math:`\pi(R_{ba}\,\pi^{-1}(p_a) + \rho_l\, t_{ba})` with
    :math:`T_{ba} = T_{cam,world}(t_b)\,T_{world,cam}(t_a)`; the homogeneous form stays finite for
    points at infinity (:math:`\rho = 0`). Both frames' row times follow the rig's rolling shutter at
    the measured rows.

    Args:
        rig: the camera rig.
        inverse_depth: initial inverse depths (1/m), ``(..., L)``.
        sigma_px: pixel noise (px).
        kernel: robust kernel, or None.
        reduction: ``"none"``, ``"sum"`` or ``"mean"``.
    """

    def __init__(
        self,
        rig: CameraRig,
        inverse_depth: torch.Tensor,
        *,
        sigma_px: float = 1.0,
        kernel: RobustKernel | None = None,
        reduction: Reduction = "none",
    ) -> None:
        super().__init__()
        self.rig = rig
        self.inverse_depth = nn.Parameter(inverse_depth.detach().clone())
        self.sigma_px = check_positive(sigma_px, "sigma_px", " of pixels", TorchsplineError)
        self.kernel = kernel
        self.reduction = reduction

    def _camera_pose(self, trajectory: SE3Spline | SplitSpline, t_cam: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        t = self.rig.exposure_time(t_cam, rows)
        world_imu = trajectory.evaluate(t, derivatives=0).pose
        return world_imu @ inverse_se3(self.rig.T_cam_imu().to(world_imu.dtype)).unsqueeze(-3)  # T_world_cam

    def predict(
        self,
        trajectory: SE3Spline | SplitSpline,
        data: FeatureTracks,
        *,
        reference_trajectory: SE3Spline | SplitSpline | None = None,
        inverse_depth: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The predicted pixels of the observations ``(..., O, 2)`` and whether each landmark is in front
        of both cameras ``(..., O)``.

        Each observation's reference pose is evaluated on its own (one trajectory query per observation
        for each of the two frames), which is what a least-squares solver linearises.

        Args:
            trajectory: ``T_world_imu``, evaluated at the observations' row times.
            data: the tracks.
            reference_trajectory: evaluated at the references' row times instead of ``trajectory``
                (:mod:`~torchspline.solvers.landmarks` gives the two their own increments).
            inverse_depth: each observation's inverse depth ``(..., O)``, instead of
                ``self.inverse_depth`` taken at ``data.landmark``.
        """
        camera = self.rig.camera
        index = data.landmark
        reference = trajectory if reference_trajectory is None else reference_trajectory
        t_ref = torch.take_along_dim(data.reference_t_cam_s, index, dim=-1)
        pixels_ref = torch.take_along_dim(data.reference_pixels, index.unsqueeze(-1), dim=-2)  # (..., O, 2)
        ref_world_cam = self._camera_pose(reference, t_ref, pixels_ref[..., 1])  # (..., O, 4, 4)
        obs_world_cam = self._camera_pose(trajectory, data.t_cam_s, data.pixels[..., 1])  # (..., O, 4, 4)
        ray = _reference_rays(camera, data).to(ref_world_cam.dtype)  # (..., O, 3) on z = 1
        if inverse_depth is None:
            inverse_depth = torch.take_along_dim(self.inverse_depth.expand(*data.reference_t_cam_s.shape), index, dim=-1)
        rho = inverse_depth.to(ref_world_cam.dtype)
        relative = inverse_se3(obs_world_cam) @ ref_world_cam  # T_b,a
        homogeneous = (relative[..., :3, :3] @ ray.unsqueeze(-1)).squeeze(-1) + rho.unsqueeze(-1) * relative[..., :3, 3]
        pixels, valid = camera.project(homogeneous)
        # h_z > 0 with rho < 0: the point h / rho lies behind both cameras (it projected as valid).
        return pixels, valid & (rho >= 0)

    def forward(
        self,
        trajectory: SE3Spline | SplitSpline,
        data: FeatureTracks,
        *,
        reference_trajectory: SE3Spline | SplitSpline | None = None,
        inverse_depth: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``(..., O, 2)`` residuals, or a scalar after a reduction; arguments as :meth:`predict`.
        Observations masked out or behind a camera give zero vectors (and zero gradients)."""
        data = data.finite_where_masked()
        pixels, valid = self.predict(trajectory, data, reference_trajectory=reference_trajectory, inverse_depth=inverse_depth)
        residual = (pixels - data.pixels) / self.sigma_px
        mask = valid if data.mask is None else valid & data.mask
        return reduce_residuals(_robust(residual, self.kernel), mask, self.reduction)

    def linearised(
        self,
        reference_trajectory: SE3Spline | SplitSpline,
        trajectory: SE3Spline | SplitSpline,
        data: FeatureTracks,
        inverse_depth: torch.Tensor,
    ) -> LandmarkLinearisation | None:
        """:meth:`forward`'s residuals ``(O, 2)`` with their Jacobians in closed form
        (:meth:`~torchspline.rig.CameraRig.linearised_relative_projection`; with a robust kernel, its
        Gauss-Newton linearisation :meth:`RobustKernel.linearised`), for unbatched tracks and each
        observation's own inverse depth ``(O,)``; None with a reduction, estimated intrinsics or a batched
        rig (whose extrinsics would broadcast against the observations, not a batch of them)."""
        if self.reduction != "none" or data.t_cam_s.ndim != 1 or self.rig.cam_imu_tangent.ndim != 1:
            return None
        data = data.finite_where_masked()
        index = data.landmark
        ray = _reference_rays(self.rig.camera, data)
        found = self.rig.linearised_relative_projection(
            reference_trajectory,
            trajectory,
            data.reference_t_cam_s[index],
            data.reference_pixels[index, 1],
            ray,
            inverse_depth,
            data.t_cam_s,
            data.pixels[..., 1],
        )
        if found is None:
            return None
        scale = 1.0 / self.sigma_px
        residual = (found.pixels - data.pixels) * scale
        d_reference, d_observation, d_depth = found.d_reference * scale, found.d_observation * scale, found.d_depth * scale
        parameters = [] if found.d_extrinsic is None else [(self.rig.cam_imu_tangent, found.d_extrinsic * scale)]
        if self.kernel is not None:
            residual, w = self.kernel.linearised(residual)
            d_reference, d_observation = w @ d_reference, w @ d_observation
            d_depth = (w @ d_depth.unsqueeze(-1)).squeeze(-1)
            parameters = [(p, w @ j) for p, j in parameters]
        mask = found.valid if data.mask is None else found.valid & data.mask
        linearisation = LandmarkLinearisation(residual, d_reference, d_observation, _POSE_OUTPUTS, d_depth, parameters, found.query_time)
        return linearisation.masked(mask)


def _reference_rays(camera: CameraModel, data: FeatureTracks) -> torch.Tensor:
    """Each observation's reference pixel unprojected to ``z = 1``, ``(..., O, 3)``: once per landmark
    and gathered where the tracks have no more landmarks than observations (every observation of a
    track shares its reference: on imu_april's corners as tracks, 144 landmarks against the 4096
    observations of a chunk, 3.7-4.7 instead of 5.5-6.5 ms, most of it the calls' own cost), else
    once per observation."""
    index = data.landmark.unsqueeze(-1)
    if data.reference_pixels.shape[-2] <= index.shape[-2]:
        return torch.take_along_dim(camera.unproject(data.reference_pixels), index, dim=-2)
    return camera.unproject(torch.take_along_dim(data.reference_pixels, index, dim=-2))


class SplineFusionObjective(nn.Module):
    """The joint objective of Spline Fusion (eq. 9): trajectory, IMU and camera residuals together.

    Each component is optional. Every quantity is an ``nn.Parameter`` of one of the modules; freeze one
    with ``requires_grad_(False)`` or :meth:`freeze` (by name prefix, e.g. ``"target.rig.line_delay"``).

    Args:
        trajectory: ``T_world_imu`` (an :class:`~torchspline.SE3Spline` or :class:`~torchspline.SplitSpline`).
        imu: an :class:`ImuResidual`, or None.
        target: a :class:`ReprojectionResidual` for calibration-target observations, or None.
        tracks: an :class:`InverseDepthReprojectionResidual` for feature tracks, or None.
    """

    def __init__(
        self,
        trajectory: SE3Spline | SplitSpline,
        *,
        imu: ImuResidual | None = None,
        target: ReprojectionResidual | None = None,
        tracks: InverseDepthReprojectionResidual | None = None,
    ) -> None:
        super().__init__()
        for name, part in (("imu", imu), ("target", target), ("tracks", tracks)):
            if part is not None and part.reduction != "none":
                raise ValueError(f"the objective sums squares itself: its {name} residual needs reduction='none', got {part.reduction!r}")
        self.trajectory = trajectory
        self.imu = imu
        self.target = target
        self.tracks = tracks

    def freeze(self, *prefixes: str) -> None:
        """Stop estimating every parameter whose name starts with one of ``prefixes``."""
        self._set_requires_grad(prefixes, False)

    def estimate(self, *prefixes: str) -> None:
        """Estimate every parameter whose name starts with one of ``prefixes``."""
        self._set_requires_grad(prefixes, True)

    def _set_requires_grad(self, prefixes: tuple[str, ...], value: bool) -> None:
        names = [name for name, _ in self.named_parameters()]
        for prefix in prefixes:
            if not any(name.startswith(prefix) for name in names):
                raise ValueError(f"no parameter of the objective starts with {prefix!r}; parameters: {', '.join(names)}")
        for name, parameter in self.named_parameters():
            if any(name.startswith(p) for p in prefixes):
                parameter.requires_grad_(value)

    def residuals(
        self, *, imu: ImuMeasurements | None = None, target: TargetObservations | None = None, tracks: FeatureTracks | None = None
    ) -> dict[str, torch.Tensor]:
        """Whitened residual vectors by kind: ``gyroscope``, ``accelerometer``, ``bias_prior``,
        ``target``, ``tracks`` (those with data and a residual module)."""
        out: dict[str, torch.Tensor] = {}
        if imu is not None and self.imu is not None:
            out.update(self.imu(self.trajectory, imu)._asdict())
        if target is not None and self.target is not None:
            out["target"] = self.target(self.trajectory, target)
        if tracks is not None and self.tracks is not None:
            out["tracks"] = self.tracks(self.trajectory, tracks)
        return out

    def residual_vector(
        self, *, imu: ImuMeasurements | None = None, target: TargetObservations | None = None, tracks: FeatureTracks | None = None
    ) -> torch.Tensor:
        """Every residual, flattened and concatenated (batch dims kept): ``(..., R)``, for least squares."""
        parts = self.residuals(imu=imu, target=target, tracks=tracks)
        if not parts:
            raise ValueError("no residuals: pass measurements for at least one configured component")
        # Target residuals are (..., F, N, 2); the others (..., M, d).
        flat = [p.flatten(-3) if name == "target" else p.flatten(-2) for name, p in parts.items()]
        batch = broadcast_shapes(*(f.shape[:-1] for f in flat))
        return torch.cat([f.expand(*batch, f.shape[-1]) for f in flat], dim=-1)

    def forward(
        self,
        *,
        imu: ImuMeasurements | None = None,
        target: TargetObservations | None = None,
        tracks: FeatureTracks | None = None,
        vector: bool = False,
    ) -> torch.Tensor:
        """The total cost: the sum of squares of every residual (the robust cost where kernels are set),
        or with ``vector=True`` the :meth:`residual_vector` (so ``torch.func.functional_call`` reaches it)."""
        residual = self.residual_vector(imu=imu, target=target, tracks=tracks)
        return residual if vector else residual.square().sum()
