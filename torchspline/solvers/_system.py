r"""The normal equations of a spline problem: terms, their batched linearisation and cost.

Shared by :mod:`~torchspline.solvers.lm` (which steps on them) and
:mod:`~torchspline.solvers.implicit` (which differentiates the solution through them); the conventions
(terms, :class:`LocalTrajectory`, batches) are written down in :mod:`~torchspline.solvers.lm`.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import nn

from ..errors import ShapeError, TorchsplineError
from ..spline import SE3Spline, SplineEvaluation, SplitSpline
from .banded import BlockBandedMatrix

Term = Callable[[nn.Module, object], torch.Tensor]


class LocalTrajectory:
    """A spline seen through a shared local increment; records the segment of each evaluation.

    Args:
        spline: the trajectory.
        local_tangent: ``(order, 6)``.
        linearisation: the spline's :meth:`~torchspline.SE3Spline.relative_linearisation`, shared by
            the terms of one linearisation (computed per evaluation when None).
    """

    def __init__(self, spline: SE3Spline | SplitSpline, local_tangent: torch.Tensor, linearisation=None) -> None:
        self.spline = spline
        self.local_tangent = local_tangent
        self.linearisation = linearisation
        self.segments: list[torch.Tensor] = []

    @property
    def time_range(self) -> tuple[float, float]:
        return self.spline.time_range

    def evaluate(self, t: torch.Tensor, derivatives: int = 2) -> SplineEvaluation:
        out, segment = self.spline.evaluate_local(t, self.local_tangent, derivatives, self.linearisation)
        self.segments.append(segment)
        return out


@dataclass
class SolverResult:
    """What a solver returns.

    Attributes:
        cost: the cost (sum of squared whitened residuals) before the first and after every accepted
            step; for a batch, the sum over sequences after every iteration.
        converged: whether a convergence test was met (for a batch: by every sequence).
        reason: why the solver stopped (for a batch: the reasons of the sequences, when they differ).
        iterations: linearisations done.
        rejected: steps rejected (cost increase, non-finite values, time range left).
        sequences: for a batched solve, one result per sequence in the flattened batch order; empty
            otherwise.
        parameters: for a differentiable solve, the solution as tensors differentiable in what the
            terms read (:mod:`~torchspline.solvers.implicit`), keyed by the objective's parameter and
            buffer names; empty otherwise.
    """

    cost: list[float] = field(default_factory=list)
    converged: bool = False
    reason: str = ""
    iterations: int = 0
    rejected: int = 0
    sequences: list[SolverResult] = field(default_factory=list)
    parameters: dict[str, torch.Tensor] = field(default_factory=dict)


class _Bound(nn.Module):
    """``forward(*args)`` runs one term on the objective; lets ``functional_call`` swap globals."""

    def __init__(self, objective: nn.Module, term: Callable[..., torch.Tensor]) -> None:
        super().__init__()
        self.objective = objective
        self.term = term

    def forward(self, *args: object) -> torch.Tensor:
        return self.term(self.objective, *args)


def _global_parameters(objective: nn.Module, spline: nn.Module) -> list[tuple[str, nn.Parameter]]:
    own = {id(p) for p in spline.parameters()}
    globals_ = [(name, p) for name, p in objective.named_parameters() if p.requires_grad and id(p) not in own]
    batch = tuple(spline.batch_shape)
    for name, p in globals_:
        if tuple(p.shape[: len(batch)]) != batch:
            raise ShapeError(f"global parameter {name} must lead with the spline's batch shape {batch}, got shape {tuple(p.shape)}")
    return globals_


def _row_segments(segment: torch.Tensor, residual: torch.Tensor, batch: tuple[int, ...]) -> torch.Tensor:
    """Each residual row's segment, ``(*batch, M)``, from the segments of the term's trajectory queries."""
    nb = len(batch)
    if not (segment.ndim > nb and tuple(segment.shape[:nb]) == batch):
        segment = segment.expand(*batch, *segment.shape)  # queries shared by the batch
    inner, queries = tuple(residual.shape[nb:-1]), tuple(segment.shape[nb:])
    if math.prod(queries) == math.prod(inner):  # one query per row, whatever the shapes
        return segment.reshape(*batch, -1)
    if inner[: len(queries)] != queries:
        # One evaluation may serve several rows (a global-shutter frame's corners): leading dims match.
        raise TorchsplineError(f"a term's residual rows {inner} must lead with the shape of its trajectory queries {queries}")
    segment = segment.reshape(*segment.shape, *([1] * (len(inner) - len(queries))))
    return segment.expand(*batch, *inner).reshape(*batch, -1)


def _linearise(objective, spline, terms, globals_, values=None, graph=False):
    """The Gauss-Newton system at the current state: band, border, corner, gradients and global sizes.

    ``values`` replaces the globals' current values (default: their detached values); with ``graph``
    the system is built inside autograd (unrolled differentiation), otherwise under ``no_grad``.
    """
    batch = tuple(spline.batch_shape)
    nb = len(batch)
    flat_batch = math.prod(batch)
    k, order = spline.num_knots, spline.order
    dtype, device = spline.control_tangent.dtype, spline.control_tangent.device
    shapes = [p.shape[nb:] for _, p in globals_]
    sizes = [math.prod(shape) for shape in shapes]
    g_total = sum(sizes)
    band = BlockBandedMatrix.zeros(batch, k, order, 6, dtype=dtype, device=device)
    border = torch.zeros(flat_batch * k * 6, g_total, dtype=dtype, device=device)
    corner = torch.zeros(*batch, g_total, g_total, dtype=dtype, device=device)
    grad_b = torch.zeros(flat_batch * k * 6, dtype=dtype, device=device)
    grad_g = torch.zeros(*batch, g_total, dtype=dtype, device=device)
    zero_local = torch.zeros(order, 6, dtype=dtype, device=device)
    zero_deltas = tuple(torch.zeros(shape, dtype=p.dtype, device=p.device) for shape, (_, p) in zip(shapes, globals_))
    names = ["objective." + n for n, _ in globals_]
    values = tuple(p.detach() for _, p in globals_) if values is None else tuple(values)
    no_graph = contextlib.nullcontext if graph else torch.no_grad
    with no_graph():
        linearisation = spline.relative_linearisation()
    for term in terms:
        bound = _Bound(objective, term)

        def f(local, *deltas, bound=bound):
            trajectory = LocalTrajectory(spline, local, linearisation)
            swapped = {name: value + delta for name, value, delta in zip(names, values, deltas)}
            residual = torch.func.functional_call(bound, swapped, (trajectory,), strict=False)
            # A term that never evaluates the trajectory (a prior) has no segments: an empty stand-in,
            # since jacfwd's auxiliary outputs must be tensors.
            segment = trajectory.segments[-1] if trajectory.segments else residual.new_zeros(0, dtype=torch.int64)
            return residual, (residual, segment)

        with no_graph():  # forward mode only: no autograd graph unless unrolling
            jacobian_of = torch.func.jacfwd(f, argnums=tuple(range(len(values) + 1)), has_aux=True)
            jacobians, (residual, segment) = jacobian_of(zero_local, *zero_deltas)
        residual = residual.to(dtype)
        if tuple(residual.shape[:nb]) != batch:
            raise TorchsplineError(f"a term's residuals must lead with the spline's batch shape {batch}, got shape {tuple(residual.shape)}")
        d = residual.shape[-1]
        r = residual.reshape(*batch, -1, d)  # (*B, M, d)
        rows = r.shape[-2]
        if rows == 0:  # e.g. the random-walk prior of a constant bias
            continue
        jac_g = torch.cat([j.reshape(*batch, rows, d, -1) for j in jacobians[1:]], -1) if values else r.new_zeros(*batch, rows, d, 0)
        corner += torch.einsum("...mdg,...mdh->...gh", jac_g, jac_g)
        grad_g += torch.einsum("...mdg,...md->...g", jac_g, r)
        if segment.numel() == 0:
            continue
        rows_segment = _row_segments(segment, residual, batch)  # (*B, M)
        jac_l = jacobians[0].reshape(*batch, rows, d, order * 6)
        band.add_local(rows_segment, jac_l.mT @ jac_l)
        offsets = (torch.arange(flat_batch, device=device) * (k * 6)).reshape(*batch, 1, 1)
        index = (rows_segment.unsqueeze(-1) * 6 + torch.arange(order * 6, device=device) + offsets).flatten()
        border.index_add_(0, index, (jac_l.mT @ jac_g).reshape(-1, g_total))
        grad_b.index_add_(0, index, (jac_l.mT @ r.unsqueeze(-1)).flatten())
    return band, border.reshape(*batch, k, 6, g_total), corner, grad_b.reshape(*batch, k, 6), grad_g, sizes


def _cost(objective, spline, terms) -> torch.Tensor:
    """Per-sequence cost, ``batch``; ``inf`` everywhere when a term leaves the spline's time range."""
    nb = len(spline.batch_shape)
    try:
        with torch.no_grad():
            return sum(term(objective, spline).square().flatten(nb).sum(-1) for term in terms)  # type: ignore[return-value]
    except TorchsplineError:  # e.g. a time shift that left the spline's time range
        return torch.full(spline.batch_shape, math.inf, dtype=spline.control_tangent.dtype, device=spline.control_tangent.device)


def marquardt_diagonal(band: BlockBandedMatrix, corner: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The Gauss-Newton matrix's diagonal, ``(*B, K, 6)`` for the band and ``(*B, G)`` for the globals,
    with 1 where it is zero (directions nothing observes: padding, unreached knots).

    Marquardt's scaling by it keeps a damped step invariant to parameter units (a line delay of
    3e-5 s/row beside biases of 0.1 m/s^2)."""
    return observed_or_one(band.diagonal()), observed_or_one(corner.diagonal(dim1=-2, dim2=-1))


def observed_or_one(diagonal: torch.Tensor) -> torch.Tensor:
    """A Gauss-Newton diagonal with 1 where it is zero (directions nothing observes), for Marquardt scaling."""
    return torch.where(diagonal > 0, diagonal, torch.ones_like(diagonal))


def damped_system(
    band: BlockBandedMatrix, corner: torch.Tensor, diag_b: torch.Tensor, diag_g: torch.Tensor, scale: torch.Tensor | float
) -> tuple[BlockBandedMatrix, torch.Tensor]:
    """Copies of the band and corner with ``scale`` (a float, or per sequence ``(*B,)``) times the
    :func:`marquardt_diagonal` added; the inputs are left as they are."""
    scale = torch.as_tensor(scale, dtype=corner.dtype, device=corner.device)
    damped = BlockBandedMatrix(band.band.clone())
    damped.add_diagonal(scale[..., None, None] * diag_b)
    return damped, corner + torch.diag_embed(scale[..., None] * diag_g)
