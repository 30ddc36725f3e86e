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

from .. import _native
from .._rowwise import rowwise_jacobian
from .._validation import broadcast_shapes
from ..errors import ShapeError, TorchsplineError
from ..lie import hat_so3, pose_from_parts, vee_so3
from ..spline import SE3Spline, SplineEvaluation, SplitSpline
from .banded import BlockBandedMatrix, SegmentBins, across_sequences

Term = Callable[[nn.Module, object], torch.Tensor]


class _TrajectoryView:
    """What a term sees of the trajectory during a linearisation: ``evaluate`` and ``time_range``;
    records the segment of each evaluation."""

    def __init__(self, spline: SE3Spline | SplitSpline) -> None:
        self.spline = spline
        self.segments: list[torch.Tensor] = []

    @property
    def time_range(self) -> tuple[float, float]:
        return self.spline.time_range


class LocalTrajectory(_TrajectoryView):
    """A spline seen through a shared local increment; records the segment of each evaluation.

    Args:
        spline: the trajectory.
        local_tangent: ``(order, 6)``.
        linearisation: the spline's :meth:`~torchspline.SE3Spline.relative_linearisation`, shared by
            the terms of one linearisation (computed per evaluation when None).
    """

    def __init__(self, spline: SE3Spline | SplitSpline, local_tangent: torch.Tensor, linearisation=None) -> None:
        super().__init__(spline)
        self.local_tangent = local_tangent
        self.linearisation = linearisation

    def evaluate(self, t: torch.Tensor, derivatives: int = 2) -> SplineEvaluation:
        out, segment = self.spline.evaluate_local(t, self.local_tangent, derivatives, self.linearisation)
        self.segments.append(segment)
        return out


# A spline evaluation as a vector per query, for the linearisation: the rotation as a body-frame error
# ``e`` (``R = R_0 (I + [e]x)`` to first order), the position, then the 3-vectors the derivatives ask
# for. Six numbers for a pose instead of twelve: the reverse pass costs one backward pass per number.
_VECTOR_FIELDS = {1: ("angular_velocity_body", "velocity_world"), 2: ("angular_acceleration_body", "acceleration_world")}


def _flatten_evaluation(out: SplineEvaluation, derivatives: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rotation R_0 (*Q, 3, 3) detached, vector (*Q, n))`` with the rotation error zero but differentiable."""
    rotation = out.pose[..., :3, :3]
    error = vee_so3(rotation.detach().mT @ rotation)  # zero, with the derivative of e
    vectors = [getattr(out, name) for d in range(1, derivatives + 1) for name in _VECTOR_FIELDS[d]]
    return rotation.detach(), torch.cat([error, out.pose[..., :3, 3], *vectors], -1)


def _unflatten_evaluation(rotation: torch.Tensor, flat: torch.Tensor, derivatives: int) -> SplineEvaluation:
    """The evaluation with rotation ``R_0 (I + [e]x)``: exact where ``e`` is zero, and so are its first derivatives."""
    pose = pose_from_parts(rotation + rotation @ hat_so3(flat[..., :3]), flat[..., 3:6])
    names = [name for d in range(1, derivatives + 1) for name in _VECTOR_FIELDS[d]]
    vectors = {name: flat[..., 6 + 3 * i : 9 + 3 * i] for i, name in enumerate(names)}
    return SplineEvaluation(pose, **vectors)


@dataclass
class _Record:
    """One trajectory evaluation of a term at the linearisation point (:class:`_RecordingTrajectory`)."""

    t: torch.Tensor  # the query times as the term passed them
    derivatives: int
    rotation: torch.Tensor  # (*Q, 3, 3)
    value: torch.Tensor  # (*Q, n): _flatten_evaluation's vector; in a probe, the leaf it read (_read_outputs)
    d_local: torch.Tensor | _native.DeferredJacobians  # (*Q, n, order * 6): with respect to the query's own local increment
    d_time: torch.Tensor | None  # (*Q, n): with respect to its time (None for int64 times)
    segment: torch.Tensor  # (*Q,)


class _RecordingTrajectory(_TrajectoryView):
    """First pass of a linearisation: evaluates the spline at the term's query times and records the
    outputs with their Jacobians with respect to each query's local increment and time: in closed form
    for an :class:`~torchspline.SE3Spline` (:meth:`~torchspline.SE3Spline.local_jacobians`), by
    reverse mode otherwise (:func:`~torchspline._rowwise.rowwise_jacobian`). With ``defer``, the
    closed-form Jacobians are left to the C sums where they apply (:class:`~torchspline._native.DeferredJacobians`)."""

    def __init__(self, spline: SE3Spline | SplitSpline, linearisation, defer: bool = False) -> None:
        super().__init__(spline)
        self.linearisation = linearisation
        self.defer = defer
        self.records: list[_Record] = []

    def evaluate(self, t: torch.Tensor, derivatives: int = 2) -> SplineEvaluation:
        spline = self.spline
        query_time, t = t, t.detach()
        timed = t.is_floating_point()
        if isinstance(spline, SE3Spline):
            with torch.no_grad():  # values only, also while the dependency probe records a graph
                distinct, inverse = _distinct_times(spline, t)
                outputs = spline.local_jacobians(distinct, derivatives, self.linearisation, defer=self.defer and inverse is None)
                segment, rotation, flat, d_local, d_time = outputs if inverse is None else (x[inverse] for x in outputs)
        else:
            queries = broadcast_shapes(tuple(spline.batch_shape), tuple(t.shape[:-1])) + (t.shape[-1],)
            dtype, device = spline.control_tangent.dtype, spline.control_tangent.device
            with torch.enable_grad():
                local = torch.zeros(*queries, spline.order, 6, dtype=dtype, device=device, requires_grad=True)
                # Times expanded to one per query, so that a time shared by the batch gets one gradient per sequence.
                query_t = t.expand(queries).clone().requires_grad_(True) if timed else t
                out, segment = spline.evaluate_local(query_t, local, derivatives, self.linearisation)
                rotation, flat = _flatten_evaluation(out, derivatives)
                jacobians = rowwise_jacobian(flat, [local, query_t] if timed else [local])
            d_local, d_time = jacobians[0].flatten(-2), jacobians[-1]
        flat = flat.detach().requires_grad_(torch.is_grad_enabled())
        self.records.append(_Record(t, derivatives, rotation, flat, d_local, d_time if timed else None, segment))
        if timed and query_time.requires_grad:  # the dependency probe (_reached_leaves) follows the time too
            flat = flat + d_time * (query_time - t).unsqueeze(-1).to(flat.dtype)  # float64 times, the spline's dtype
        return _unflatten_evaluation(rotation, flat, derivatives)


def _distinct_times(spline: SE3Spline, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``(distinct, inverse)`` with ``distinct[inverse] == t`` for the query times ``t`` ``(M,)`` of an
    unbatched spline that repeat (every row of a global-shutter frame, each observation's reference),
    so that the spline's outputs and their Jacobians are computed once per time; ``(t, None)`` otherwise.
    On imu_april's corners as tracks, a chunk of 4096 observations has about 30 distinct frame times
    and fewer reference times."""
    if tuple(spline.batch_shape) or t.ndim != 1 or t.numel() < 2:
        return t, None
    distinct, inverse = torch.unique(t, sorted=True, return_inverse=True)
    if 2 * distinct.numel() > t.numel():  # the gathers would cost about what they save
        return t, None
    return distinct, inverse


class _LinearisedTrajectory(_TrajectoryView):
    """Second pass of a linearisation: the recorded evaluation replayed as a first-order function of
    an increment ``(n,)`` shared by every query's flattened outputs and of the query times, so that
    ``torch.func.jacfwd`` runs through the term's own operations only; the chain rule through the
    recorded output Jacobians then gives the control-pose blocks."""

    def __init__(
        self, spline: SE3Spline | SplitSpline, record: _Record, output_increment: torch.Tensor, outputs: torch.Tensor | None = None
    ) -> None:
        super().__init__(spline)
        self.record = record
        # The increment of the flattened outputs ``outputs`` (int64, ``(k,)``) only, the others held
        # at their values (a term whose residuals do not move with them); None: all ``(n,)``.
        self.output_increment = output_increment
        self.outputs = outputs

    def evaluate(self, t: torch.Tensor, derivatives: int = 2) -> SplineEvaluation:
        record = self.record
        if self.segments or record.derivatives != derivatives:
            raise TorchsplineError("a term must evaluate the trajectory the same way on every call during a linearisation")
        increment = self.output_increment
        if self.outputs is not None:
            selector = torch.nn.functional.one_hot(self.outputs, record.value.shape[-1]).to(record.value.dtype)  # (k, n)
            increment = increment @ selector
        flat = record.value + increment
        if record.d_time is not None:
            flat = flat + record.d_time * (t - record.t).unsqueeze(-1).to(flat.dtype)  # float64 times, the spline's dtype
        self.segments.append(record.segment)
        return _unflatten_evaluation(record.rotation, flat, derivatives)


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


def _per_row(query_values: torch.Tensor, residual: torch.Tensor, batch: tuple[int, ...], trailing: int) -> torch.Tensor:
    """Per-query values ``(*Q, *E)`` (``len(E) == trailing``) repeated for each residual row that the
    query serves: ``(*batch, M, *E)`` for residuals ``(*batch, ..., d)`` with ``M`` rows."""
    nb = len(batch)
    extra = tuple(query_values.shape[query_values.ndim - trailing :])
    if not (query_values.ndim - trailing > nb and tuple(query_values.shape[:nb]) == batch):
        query_values = query_values.expand(*batch, *query_values.shape)  # queries shared by the batch
    queries = tuple(query_values.shape[nb : query_values.ndim - trailing])
    inner = tuple(residual.shape[nb:-1])
    if math.prod(queries) == math.prod(inner):  # one query per row, whatever the shapes
        return query_values.reshape(*batch, -1, *extra)
    if inner[: len(queries)] != queries:
        # One evaluation may serve several rows (a global-shutter frame's corners): leading dims match.
        raise TorchsplineError(f"a term's residual rows {inner} must lead with the shape of its trajectory queries {queries}")
    expanded = query_values.reshape(*batch, *queries, *([1] * (len(inner) - len(queries))), *extra)
    return expanded.expand(*batch, *inner, *extra).reshape(*batch, -1, *extra)


def _reached_leaves(output: torch.Tensor, leaves: tuple[torch.Tensor, ...]) -> list[bool]:
    """Which of ``leaves`` the autograd graph of ``output`` reaches: a structural dependency (a
    derivative that happens to be zero at this point still counts), found by walking the graph, no
    backward pass."""
    wanted = {id(leaf): i for i, leaf in enumerate(leaves)}
    reached = [False] * len(leaves)
    stack, seen = [output.grad_fn], set()
    while stack:
        node = stack.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        leaf = getattr(node, "variable", None)  # an AccumulateGrad node
        if leaf is not None and id(leaf) in wanted:
            reached[wanted[id(leaf)]] = True
        stack.extend(next_node for next_node, _ in node.next_functions)
    return reached


def _read_outputs(output: torch.Tensor, record: _Record) -> torch.Tensor:
    """The flattened spline outputs ``(k,)`` (int64 indices into ``record.value``'s last dim) that
    ``output`` has a non-zero derivative in at this point, from one backward pass with fixed weights in
    [0.5, 1.5] (a cancellation to exactly zero would need weights tuned to the Jacobian). The others'
    Jacobian columns are zero here, so the second pass leaves them out exactly; an IMU term never
    reads the position and the world-frame velocity (6 of its 18)."""
    leaf = record.value
    n = leaf.shape[-1]
    if not (output.requires_grad and leaf.requires_grad):
        return torch.arange(n, device=leaf.device)
    weights = 1.0 + 0.5 * torch.sin(torch.arange(output.numel(), dtype=output.dtype, device=output.device) * 12.9898)
    try:
        (gradient,) = torch.autograd.grad(output, leaf, weights.reshape(output.shape), allow_unused=True)
    except RuntimeError:  # an operation without a backward formula: carry every output, as forward mode can
        return torch.arange(n, device=leaf.device)
    if gradient is None:
        return torch.zeros(0, dtype=torch.int64, device=leaf.device)
    return torch.nonzero(gradient.ne(0).reshape(-1, n).any(0)).squeeze(-1)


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
    # Closed forms (ClosedFormTerm) read the globals' current values and build no graph.
    closed_forms = not graph and values is None
    values = tuple(p.detach() for _, p in globals_) if values is None else tuple(values)
    no_graph = contextlib.nullcontext if graph else torch.no_grad
    with no_graph():
        linearisation = spline.relative_linearisation()
    offsets_g = [sum(sizes[:i]) for i in range(len(sizes))]
    for term in terms:
        closed = _closed_form_jacobians(term, objective, spline, linearisation, globals_) if closed_forms else None
        if closed is None:
            closed = _forward_jacobians(term, objective, spline, linearisation, globals_, values, shapes, graph)
        r, jac_l, jac_g, used, segment = closed
        rows, d = r.shape[-2], r.shape[-1]
        if rows == 0:  # e.g. the random-walk prior of a constant bias
            continue
        # The columns of the globals the term depends on.
        columns = torch.tensor([offsets_g[i] + c for i in used for c in range(sizes[i])], dtype=torch.int64, device=device)
        if jac_l is not None and _native_sums(band, grad_b, border, corner, grad_g, columns, r, jac_l, jac_g, segment, batch):
            continue
        if isinstance(jac_l, _native.ChainedJacobian):  # the torch sums: the Jacobians multiplied out
            jac_l = jac_l.product()
        corner[..., columns[:, None], columns] += torch.einsum("...mdg,...mdh->...gh", jac_g, jac_g)
        grad_g[..., columns] += torch.einsum("...mdg,...md->...g", jac_g, r)
        if jac_l is None:
            continue
        bins = SegmentBins(across_sequences(segment, batch, k), flat_batch * k)
        part = border.new_zeros(border.shape[0], columns.numel()) if used else None
        jac_g_rows = jac_g.reshape(-1, d, columns.numel()) if used else None
        bins.accumulate(band, grad_b, jac_l.reshape(-1, d, order * 6), r.reshape(-1, d), part, jac_g_rows)
        if used:
            border[:, columns] += part
    return band, border.reshape(*batch, k, 6, g_total), corner, grad_b.reshape(*batch, k, 6), grad_g, sizes


def _chained(d_outputs: torch.Tensor, record: _Record, outputs: torch.Tensor, residual: torch.Tensor, batch: tuple[int, ...]):
    """The rows' control-pose Jacobians ``d_outputs @ d_local[outputs]`` ``(*batch, M, d, 6 N)`` as a
    :class:`~torchspline._native.ChainedJacobian` over the flattened batch, each row pointing at its
    query's recorded output Jacobians (:func:`_per_row`), multiplied out only where the C sums do not
    apply (:meth:`~torchspline._native.ChainedJacobian.product`)."""
    d_local = record.d_local
    queries = d_local.shape[:-2]
    deferred = isinstance(d_local, _native.DeferredJacobians)
    flat_local = d_local if deferred else d_local.reshape(-1, *d_local.shape[-2:])
    index = torch.arange(math.prod(queries), device=d_local.device).reshape(queries)
    query = _per_row(index, residual, batch, 0)
    flat = math.prod(batch)
    rows, d = d_outputs.shape[-3], d_outputs.shape[-2]
    return _native.ChainedJacobian(d_outputs.reshape(flat, rows, d, -1), flat_local, outputs, query.reshape(flat, rows))


def _native_sums(band, grad_b, border, corner, grad_g, columns, r, jac_l, jac_g, segment, batch) -> bool:
    """A term's Gauss-Newton sums added by the C loop (:func:`torchspline._native.normal_equations`),
    as the binned sums and einsums of :func:`_linearise` add them; False (nothing added) where it does
    not apply. The globals' sums go to compact copies over ``columns`` first, then to theirs."""
    flat, (rows, d), g = math.prod(batch), r.shape[-2:], columns.numel()
    k = band.band.shape[-4]
    parts = (border.new_zeros(flat, 6 * k, g), corner.new_zeros(flat, g, g), grad_g.new_zeros(flat, g))
    jacobian = jac_l if isinstance(jac_l, _native.ChainedJacobian) else jac_l.reshape(flat, rows, d, -1)
    rows_of = (segment.expand(*batch, rows).reshape(flat, rows), jacobian, r.reshape(flat, rows, d))
    rows_of += (jac_g.reshape(flat, rows, d, g),)
    if not _native.normal_equations(*rows_of, band.band.view(flat, *band.band.shape[-4:]), grad_b.view(flat, -1), *parts):
        return False
    if g == 0:
        return True
    border[:, columns] += parts[0].reshape(-1, g)
    corner[..., columns[:, None], columns] += parts[1].reshape(*batch, g, g)
    grad_g[..., columns] += parts[2].reshape(*batch, g)
    return True


def _check_batch(residual: torch.Tensor, batch: tuple[int, ...]) -> None:
    if tuple(residual.shape[: len(batch)]) != batch:
        raise TorchsplineError(f"a term's residuals must lead with the spline's batch shape {batch}, got shape {tuple(residual.shape)}")


def global_blocks(globals_, sizes, lead, dtype, direct, through_time) -> tuple[list[int], list[torch.Tensor]]:
    """A closed form's Jacobian blocks ``(*lead, size)`` in the globals it depends on, in ``dtype``:
    each global's direct part (``direct[id(p)]``) plus, for each query time ``(d_time (*lead),
    derivatives)``, the rows' derivative in that time times the time's derivative in the global
    (``derivatives[id(p)]``, one value per row). Returns the indices of the globals with a block and
    their blocks, in ``globals_``' order."""
    *rows, d = lead
    used, blocks = [], []
    for i, ((_, p), size) in enumerate(zip(globals_, sizes)):
        block = direct[id(p)].to(dtype).reshape(*rows, d, size) if id(p) in direct else None
        for d_time, derivatives in through_time:
            if id(p) in derivatives:
                shifted = d_time.unsqueeze(-1) * derivatives[id(p)].to(dtype).reshape(*rows, 1, size)
                block = shifted if block is None else block + shifted
        if block is not None:
            used.append(i)
            blocks.append(block)
    return used, blocks


def _closed_form_jacobians(term, objective, spline, linearisation, globals_):
    """A :class:`~torchspline._term_linearisation.ClosedFormTerm`'s Jacobians, as
    :func:`_forward_jacobians` returns them, through the spline outputs' recorded Jacobians; None for
    other terms, other splines, and where the term has no closed form."""
    linearise = getattr(term, "linearise", None)
    if linearise is None or not isinstance(spline, SE3Spline):
        return None
    recorder = _RecordingTrajectory(spline, linearisation, defer=True)
    with torch.no_grad():
        found = linearise(objective, recorder)
    if found is None:
        return None
    if len(recorder.records) > 1:
        raise TorchsplineError(f"a closed-form term must evaluate the trajectory once at most, it did {len(recorder.records)} times")
    if not recorder.records and (found.outputs or found.query_time or found.d_outputs.shape[-1]):
        # Derivatives in outputs that no evaluation recorded: e.g. a linearisation that evaluated
        # another trajectory than the one it was given.
        raise TorchsplineError("a closed-form term with spline outputs must evaluate the trajectory it is given, it did not evaluate it")
    batch = tuple(spline.batch_shape)
    nb = len(batch)
    dtype = spline.control_tangent.dtype
    residual = found.residual.to(dtype)
    _check_batch(residual, batch)
    d = residual.shape[-1]
    r = residual.reshape(*batch, -1, d)
    rows = r.shape[-2]
    sizes = [math.prod(p.shape[nb:]) for _, p in globals_]
    direct = {id(p): j for p, j in found.parameters}
    jac_l, d_time, segment = None, None, residual.new_zeros(0, dtype=torch.int64)  # a prior: no trajectory
    if recorder.records:
        record = recorder.records[0]
        outputs = torch.tensor(found.outputs, dtype=torch.int64, device=residual.device)
        d_outputs = found.d_outputs.to(dtype).reshape(*batch, rows, d, outputs.numel())
        jac_l = _chained(d_outputs, record, outputs, residual, batch)
        if found.query_time and record.d_time is not None:  # the residuals' derivative in their query time
            d_time = (d_outputs @ _per_row(record.d_time[..., outputs], residual, batch, 1).unsqueeze(-1)).squeeze(-1)
        segment = _per_row(record.segment, residual, batch, 0)
    through_time = [(d_time, {id(p): j for p, j in found.query_time})] if d_time is not None else []
    used, blocks = global_blocks(globals_, sizes, (*batch, rows, d), dtype, direct, through_time)
    jac_g = torch.cat(blocks, -1) if blocks else r.new_zeros(*batch, rows, d, 0)
    return r, jac_l, jac_g, used, segment


def _forward_jacobians(term, objective, spline, linearisation, globals_, values, shapes, graph):
    """One term's whitened residuals and Jacobians at the current state, by forward mode through the
    term (module docstring of :mod:`~torchspline.solvers.lm`): ``(r (*B, M, d), jac_l (*B, M, d,
    order * 6), as a :class:`~torchspline._native.ChainedJacobian` through a first pass's record
    (:func:`_chained`), or None for a term that never evaluates the trajectory, jac_g (*B, M, d,
    G_used), used (the indices of the globals in jac_g), segment (*B, M))``."""
    batch = tuple(spline.batch_shape)
    order = spline.order
    dtype, device = spline.control_tangent.dtype, spline.control_tangent.device
    names = ["objective." + n for n, _ in globals_]
    zero_local = torch.zeros(order, 6, dtype=dtype, device=device)
    zero_deltas = tuple(torch.zeros(shape, dtype=p.dtype, device=p.device) for shape, (_, p) in zip(shapes, globals_))
    no_graph = contextlib.nullcontext if graph else torch.no_grad
    bound = _Bound(objective, term)
    record, outputs = None, None
    used = list(range(len(values)))
    if not graph:
        # First pass: the spline's outputs and their derivatives per query (_RecordingTrajectory),
        # and which globals the term depends on at all, so that the second pass carries tangent
        # directions for those only (a camera term never reads an IMU bias).
        recorder = _RecordingTrajectory(spline, linearisation, defer=True)
        leaves = tuple(value.detach().requires_grad_(True) for value in values)
        with torch.enable_grad():
            probe = torch.func.functional_call(bound, dict(zip(names, leaves)), (recorder,), strict=False)
        used = [i for i, reached in enumerate(_reached_leaves(probe, leaves)) if reached]
        record = recorder.records[0] if len(recorder.records) == 1 else None
        outputs = _read_outputs(probe, record) if record is not None else None
        del probe

    def f(local, *deltas):
        if record is None:
            trajectory = LocalTrajectory(spline, local, linearisation)
        else:
            trajectory = _LinearisedTrajectory(spline, record, local, outputs)
        swapped = dict(zip(names, values))
        for i, delta in zip(used, deltas):
            swapped[names[i]] = values[i] + delta
        residual = torch.func.functional_call(bound, swapped, (trajectory,), strict=False)
        # A term that never evaluates the trajectory (a prior) has no segments: an empty stand-in,
        # since jacfwd's auxiliary outputs must be tensors.
        segment = trajectory.segments[-1] if trajectory.segments else residual.new_zeros(0, dtype=torch.int64)
        return residual, (residual, segment)

    first = zero_local if record is None else record.value.new_zeros(len(outputs))
    with no_graph():  # forward mode only: no autograd graph unless unrolling
        jacobian_of = torch.func.jacfwd(f, argnums=tuple(range(len(used) + 1)), has_aux=True)
        jacobians, (residual, segment) = jacobian_of(first, *(zero_deltas[i] for i in used))
    residual = residual.to(dtype)
    _check_batch(residual, batch)
    d = residual.shape[-1]
    r = residual.reshape(*batch, -1, d)  # (*B, M, d)
    rows = r.shape[-2]
    jac_g = torch.cat([j.reshape(*batch, rows, d, -1) for j in jacobians[1:]], -1) if used else r.new_zeros(*batch, rows, d, 0)
    if segment.numel() == 0 or rows == 0:
        return r, None, jac_g, used, segment
    if record is None:
        jac_l = jacobians[0].reshape(*batch, rows, d, order * 6)
    else:  # the chain rule through the recorded output Jacobians
        jac_l = _chained(jacobians[0].reshape(*batch, rows, d, -1).to(dtype), record, outputs, residual, batch)
    return r, jac_l, jac_g, used, _per_row(segment, residual, batch, 0)


def _cost(objective, spline, terms) -> torch.Tensor:
    """Per-sequence cost, ``batch``: ``inf`` for each sequence whose terms asked for a time outside its
    range (a time shift that left the spline, or its own end in a padded batch:
    :meth:`~torchspline.SE3Spline.out_of_range_sequences`), and everywhere when a term raised."""
    batch = tuple(spline.batch_shape)
    dtype, device = spline.control_tangent.dtype, spline.control_tangent.device
    try:
        with torch.no_grad(), spline.out_of_range_sequences() as outside:
            cost = sum(term(objective, spline).square().flatten(len(batch)).sum(-1) for term in terms)
    except TorchsplineError:  # a term's own refusal: no sequence's cost is known
        return torch.full(batch, math.inf, dtype=dtype, device=device)
    return torch.where(outside.to(device), math.inf, cost)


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
