r"""Levenberg-Marquardt for spline problems with landmarks: inverse depths eliminated by a Schur complement.

Target-free fusion (Spline Fusion eqs. 6 and 9) adds to the unknowns of :mod:`~torchspline.solvers.lm`
one inverse depth :math:`\rho_l` per landmark, along the ray of its reference observation, and residuals
that read the trajectory at *two* times: the reference observation's row time and the observation's.
The two segments may be far apart, so :math:`J^\top J` is no longer banded; with ``K`` control poses
and ``G`` globals its trajectory-and-globals part ``x`` is held by knot blocks
(:class:`~torchspline.solvers._knot_blocks.KnotBlockMatrix`: a band, the few farther blocks by keys,
the globals' rows dense), not dense: ``(6K + G)²`` was 10.4 GB for 10 minutes at 0.1 s knots. Each
observation touches a single landmark, so the landmark block is diagonal and is eliminated exactly:

.. math::

   (H_{xx} - H_{xl} H_{ll}^{-1} H_{lx})\,\delta x = -g_x + H_{xl} H_{ll}^{-1} g_l, \qquad
   \delta\rho = -H_{ll}^{-1} (g_l + H_{lx}\,\delta x),

with the Marquardt damping added to both diagonals before the elimination (so the step is the damped
step of the full system). The coupling :math:`H_{lx}` is stored by rows, each landmark's from its first
knot to its last (:mod:`~torchspline.solvers._coupling`): a track touches a few knots, and the dense
``(L, 6K + G)`` matrix and its product had made a 3-minute recording cost 2.1 GB and 5.7 TFLOP a step.
The reduced matrix is factored by a dense Cholesky, or, where the sparsity
allows and it is cheaper, the same system is solved by a block band and a dense border: the knots
coupled far apart and the long tracks' landmarks in the border, the short tracks eliminated
(:mod:`~torchspline.solvers._band_border`).

A *landmark term* is a function ``term(objective, reference_trajectory, trajectory, rows,
inverse_depth)`` returning whitened residuals ``(n, d)`` of the observations ``rows`` (int64 ``(n,)``)
given each row's inverse depth ``(n,)``; it evaluates ``reference_trajectory`` once at the rows'
reference times and ``trajectory`` once at their own times (one query per row each). It is
linearised as the terms of :mod:`~torchspline.solvers.lm` are: both trajectories' outputs with their
derivatives per query first, then ``torch.func.jacfwd`` through the term with each trajectory replayed
as a first-order function of its own output increment, which gives every row's blocks at both
segments; an increment shared by all rows stands for "this row's inverse depth" (a row reads one
landmark). A term that knows its Jacobians (``LandmarkTerm.linearise``, as :func:`~torchspline.fuse.fuse_tracks`'
feature tracks do) returns them in both queries' outputs, the inverse depth and the globals in place of
that second pass. Rows are linearised in chunks to bound memory. The other terms are those of :mod:`~torchspline.solvers.lm` (IMU, priors).

Only unbatched problems are taken. The gauge (a translation and a yaw, for visual-inertial data) is
left to the damping: no step is forced along it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from .._term_linearisation import LandmarkLinearisation
from ..errors import ShapeError, TorchsplineError
from ..spline import SE3Spline, SplitSpline
from . import _band_border
from ._coupling import LandmarkCoupling, first_of_each
from ._knot_blocks import KnotBlockMatrix
from ._system import (
    SolverResult,
    Term,
    _Bound,
    _cost,
    _global_parameters,
    _linearise,
    _LinearisedTrajectory,
    _reached_leaves,
    _RecordingTrajectory,
    global_blocks,
    observed_or_one,
)
from .banded import SegmentBins

__all__ = ["LandmarkTerm", "landmark_levenberg_marquardt"]

# The knot blocks of H_xx stored as a band (:class:`KnotBlockMatrix`), the farther ones by keys: the
# IMU reaches an order, a short feature track its length (the simulated ones up to 32 knots).
_NEAR_KNOTS = 32


@dataclass
class LandmarkTerm:
    """Residuals of landmark observations for :func:`landmark_levenberg_marquardt`.

    Attributes:
        residual: ``residual(objective, reference_trajectory, trajectory, rows, inverse_depth) -> (n, d)``
            (module docstring).
        landmark: the landmark each observation reads, int64 ``(R,)``, indexing the inverse depths.
        chunk_rows: observations linearised at once (memory grows with it). On EuRoC imu_april's
            corners as tracks a linearisation took 2.7-2.8 s in chunks of 4096, 2.2-2.4 s in chunks
            of 8192 to 32768 (each chunk's torch calls cost about the same whatever its size).
        linearise: optional, the same arguments ``-> LandmarkLinearisation | None``
            (:class:`~torchspline._term_linearisation.LandmarkLinearisation`): the residuals with their
            Jacobians in closed form, evaluating each trajectory once; where it gives None (or is
            absent) the rows are linearised by forward mode through ``residual``.
    """

    residual: Callable[..., torch.Tensor]
    landmark: torch.Tensor
    chunk_rows: int = 8192
    linearise: Callable[..., LandmarkLinearisation | None] | None = None

    def __post_init__(self) -> None:
        if self.landmark.ndim != 1 or self.landmark.dtype != torch.int64:
            raise ShapeError(f"landmark must be an int64 tensor of shape (R,), got {self.landmark.dtype} {tuple(self.landmark.shape)}")
        if self.chunk_rows < 1:
            raise ValueError(f"chunk_rows must be positive, got {self.chunk_rows}")


def _landmark_cost(objective, spline, landmark_terms, inverse_depth) -> float:
    total = 0.0
    with torch.no_grad():
        for term in landmark_terms:
            rows = torch.arange(len(term.landmark), device=term.landmark.device)
            total += float(term.residual(objective, spline, spline, rows, inverse_depth[term.landmark]).square().sum())
    return total


def _total_cost(objective, spline, terms, landmark_terms, inverse_depth) -> float:
    try:
        return float(_cost(objective, spline, terms)) + _landmark_cost(objective, spline, landmark_terms, inverse_depth)
    except TorchsplineError:  # a time offset that left the spline's time range
        return math.inf


class _System:
    """The damped-to-be normal equations: ``h_xx`` ``(N, N)`` (by knot blocks, a
    :class:`~torchspline.solvers._knot_blocks.KnotBlockMatrix`, where ``knots`` is given; dense, for
    rows at any columns, where not), ``g_x`` ``(N,)``, diagonal ``h_ll``
    ``(L,)``, ``g_l`` ``(L,)`` and the coupling ``H_lx`` ``(L, N)`` by rows (``coupling``, a
    :class:`~torchspline.solvers._coupling.LandmarkCoupling`), for ``N = 6 K + G``. With ``knots``
    (``(K, order)``: the first ``6 K`` columns are the control poses') :meth:`step` solves by a band
    and a border where that is cheaper (:mod:`~torchspline.solvers._band_border`). Rows are added
    with :meth:`add_rows`, then :meth:`finish` lays out the coupling before the first step."""

    def __init__(self, n: int, landmarks: int, dtype: torch.dtype, device: torch.device, knots: tuple[int, int] | None = None) -> None:
        # By knot blocks where the knots are known (the solver's systems), dense otherwise.
        self.h_xx: torch.Tensor | KnotBlockMatrix = (
            torch.zeros(n, n, dtype=dtype, device=device)
            if knots is None
            else KnotBlockMatrix(knots[0], 6, n - 6 * knots[0], _NEAR_KNOTS, dtype, device)
        )
        self.g_x = torch.zeros(n, dtype=dtype, device=device)
        self.h_ll = torch.zeros(landmarks, dtype=dtype, device=device)
        self.g_l = torch.zeros(landmarks, dtype=dtype, device=device)
        self.coupling = LandmarkCoupling(landmarks, n, n if knots is None else 6 * knots[0], dtype, device)
        self.knots = knots
        self._plan: _band_border.BandBorderPlan | None = None
        self._planned = False

    def add_rows(
        self,
        jac_x: torch.Tensor,
        columns: torch.Tensor,
        jac_l: torch.Tensor,
        landmark: torch.Tensor,
        residual: torch.Tensor,
        key: torch.Tensor,
    ) -> None:
        """Rows' contributions: ``jac_x`` ``(n, d, C)`` at ``columns`` ``(n, C)`` (repeats add up),
        ``jac_l`` ``(n, d)`` at ``landmark`` ``(n,)``, ``residual`` ``(n, d)``; ``key`` ``(n,)`` int64
        is equal for rows with equal columns (the solver's: the two segments, ``segment_a K + segment_b``).

        Rows with the same key are summed in bins before they are scattered
        (:class:`~torchspline.solvers.banded.SegmentBins`): ``C x C`` per bin instead of per row. A
        chunk of 4096 observations of the fusion problem has 170-330 distinct column sets; one row at
        a time, these scatters were 29 % of the linearisation (docs/benchmarks.md). The sets come from
        the keys because ``torch.unique(columns, dim=0)`` took 10 ms per chunk, against 0.2 ms (7 of
        the 86 s of ``torchspline fuse`` on EuRoC imu_april).
        """
        n_all = self.h_xx.shape[0]
        which, first = first_of_each(key)
        sets = columns[first]  # (sets, C): one row's columns per key
        bins = SegmentBins(which, sets.shape[0])
        jac_bins = bins.gather(jac_x).flatten(1, 2)  # (bins, capacity d, C)
        bin_columns = sets[bins.segment]  # (bins, C)
        if isinstance(self.h_xx, KnotBlockMatrix):
            self.h_xx.add_grams(bin_columns, jac_bins.mT @ jac_bins)
        else:
            flat = bin_columns.unsqueeze(-1) * n_all + bin_columns.unsqueeze(-2)
            self.h_xx.view(-1).index_add_(0, flat.flatten(), (jac_bins.mT @ jac_bins).flatten())
        residual_bins = bins.gather(residual).flatten(1).unsqueeze(-1)
        self.g_x.index_add_(0, bin_columns.flatten(), (jac_bins.mT @ residual_bins).flatten())
        self.h_ll.index_add_(0, landmark, jac_l.square().sum(-1))
        self.g_l.index_add_(0, landmark, (jac_l * residual).sum(-1))
        self.coupling.add(landmark, columns, (jac_l.unsqueeze(-2) @ jac_x).squeeze(-2), key)

    def finish(self) -> None:
        """Lay out the coupling of the rows added (:meth:`LandmarkCoupling.finalise`)."""
        self.coupling.finalise()

    def step(self, damping: float) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The damped step ``(δx, δρ)``; None when the reduced matrix is not positive definite."""
        damping_x, damping_l = self._damping(damping)
        if self._plan is not None:
            return _band_border.step(self._plan, self.h_xx, self.g_x, self.h_ll, self.g_l, self.coupling, damping_x, damping_l)
        dense = self._dense_factor(damping_x, damping_l)
        if dense is None:
            return None
        factor, h_ll = dense
        right = -self.g_x + self.coupling.rmatvec(self.g_l / h_ll)
        step_x = torch.cholesky_solve(right.unsqueeze(-1), factor).squeeze(-1)
        step_l = -(self.g_l + self.coupling.matvec(step_x)) / h_ll
        return step_x, step_l

    def globals_columns(self, hold_x: torch.Tensor, hold_l: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The globals' columns of the inverse of the matrix with ``hold_x`` ``(N,)`` and ``hold_l``
        ``(L,)`` added to its diagonals (the globals are the last ``G`` of the ``N`` x columns):
        ``(x rows (N, G), landmark rows (L, G))``, whose last ``G`` x rows are the globals' block; None
        when it is not positive definite. For the solver's systems (by knot blocks) only."""
        self._plan_once()
        if self._plan is not None:
            columns_x = _band_border.globals_columns(self._plan, self.h_xx, self.h_ll, self.coupling, hold_x, hold_l)
        else:
            dense = self._dense_factor(hold_x, hold_l)
            columns_x = None
            if dense is not None:
                n, g = dense[0].shape[0], self.h_xx.globals_size
                unit = dense[0].new_zeros(n, g)
                unit[n - g :] = torch.eye(g, dtype=unit.dtype, device=unit.device)
                columns_x = torch.cholesky_solve(unit, dense[0])
        if columns_x is None:
            return None
        # The landmarks' rows from the x rows, as a step's (h_ll δρ + H_lx δx = 0 for these right sides).
        products = torch.stack([self.coupling.matvec(column) for column in columns_x.unbind(-1)], -1)
        return columns_x, -products / (self.h_ll + hold_l).unsqueeze(-1)

    def _damping(self, damping: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The damping of both diagonals (Marquardt's scaling: directions nothing observes, unreached
        knots and unseen landmarks, get 1)."""
        self._plan_once()
        return damping * observed_or_one(self.h_xx.diagonal()), damping * observed_or_one(self.h_ll)

    def _plan_once(self) -> None:
        """The band and border's plan, at the first call: the sparsity is the same at every damping."""
        if self.knots is not None and not self._planned:
            self._plan, self._planned = _band_border.plan(self.h_xx, self.coupling, *self.knots), True

    def _dense_factor(self, damping_x: torch.Tensor, damping_l: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The Cholesky factor of the damped reduced matrix ``(N, N)`` and the damped ``h_ll`` ``(L,)``;
        None when it is not positive definite. The dense path (small systems, or a sparsity the band
        cannot use): one (N, N) matrix, whose lower triangle LAPACK reads (symmetrising it first, as
        this did, cost 0.3 of 0.8 s a step at N = 4,500, docs/benchmarks.md)."""
        h_ll = self.h_ll + damping_l
        reduced = self.h_xx.to_dense() if isinstance(self.h_xx, KnotBlockMatrix) else self.h_xx.clone()
        self.coupling.subtract_gram(reduced, 1.0 / h_ll, torch.arange(len(h_ll), device=h_ll.device))
        reduced.diagonal().add_(damping_x)
        factor, info = torch.linalg.cholesky_ex(reduced)
        return None if int(info) != 0 else (factor, h_ll)


@dataclass
class _Unknowns:
    """The control poses' tangent ``(K, 6)``, the globals and the inverse depths ``(L,)`` as saved
    (:meth:`saved`), which :meth:`restore` sets them back to, plus increments where given."""

    spline: SE3Spline | SplitSpline
    globals_: list[tuple[str, nn.Parameter]]
    inverse_depth: nn.Parameter
    tangent: torch.Tensor
    values: list[torch.Tensor]
    depth: torch.Tensor

    @classmethod
    def saved(cls, spline, globals_, inverse_depth) -> _Unknowns:
        values = [p.detach().clone() for _, p in globals_]
        return cls(spline, globals_, inverse_depth, spline.control_tangent.detach().clone(), values, inverse_depth.detach().clone())

    @torch.no_grad()
    def restore(self, step_x: torch.Tensor | None = None, step_l: torch.Tensor | None = None) -> None:
        """Set the unknowns to the saved values, plus ``step_x`` ``(N,)`` (the control poses' ``6 K``
        entries, then the globals') and ``step_l`` ``(L,)`` where given."""
        tangent = self.spline.control_tangent
        k = tangent.shape[-2]
        tangent.copy_(self.tangent if step_x is None else self.tangent + step_x[: 6 * k].reshape(k, 6).to(tangent.dtype))
        offset = 6 * k
        for (_, p), old in zip(self.globals_, self.values):
            p.copy_(old if step_x is None else old + step_x[offset : offset + p.numel()].reshape(p.shape).to(p.dtype))
            offset += p.numel()
        self.inverse_depth.copy_(self.depth if step_l is None else self.depth + step_l.to(self.depth.dtype))


def _linearise_landmarks(objective, spline, terms, landmark_terms, globals_, inverse_depth) -> _System:
    k, order = spline.num_knots, spline.order
    dtype, device = spline.control_tangent.dtype, spline.control_tangent.device
    band, border, corner, grad_b, grad_g, sizes = _linearise(objective, spline, terms, globals_)
    g_total = sum(sizes)
    n = 6 * k + g_total
    system = _System(n, inverse_depth.shape[0], dtype, device, knots=(k, order))
    system.h_xx.add_band(band.band, border.reshape(6 * k, g_total), corner)
    system.g_x[: 6 * k] = grad_b.flatten()
    system.g_x[6 * k :] = grad_g

    names = ["objective." + name for name, _ in globals_]
    values = tuple(p.detach() for _, p in globals_)
    zero_deltas = tuple(torch.zeros_like(v) for v in values)
    zero_depth = torch.zeros((), dtype=inverse_depth.dtype, device=device)
    depth = inverse_depth.detach()
    offsets = [6 * k + sum(sizes[:i]) for i in range(len(sizes))]
    with torch.no_grad():
        linearisation = spline.relative_linearisation()
    for term in landmark_terms:
        bound = _Bound(objective, term.residual)
        total_rows = len(term.landmark)
        for start in range(0, total_rows, term.chunk_rows):
            rows = torch.arange(start, min(start + term.chunk_rows, total_rows), device=device)
            landmark = term.landmark[rows]
            if term.linearise is not None and _add_closed_form(
                system, objective, spline, linearisation, term, rows, landmark, depth, offsets, sizes, globals_
            ):
                continue

            # Two passes, as in solvers._system._linearise: both trajectories' outputs with their
            # derivatives per query and which globals the term reads at all, then forward mode through
            # the term's own operations with both trajectories replayed as first-order functions of
            # one increment each, carrying tangent directions for the globals it reads only (the
            # reprojection term of fuse_tracks reads none of the IMU biases: 43 directions -> 37).
            recorders = (_RecordingTrajectory(spline, linearisation), _RecordingTrajectory(spline, linearisation))
            leaves = tuple(value.detach().requires_grad_(True) for value in values)
            with torch.enable_grad():
                probe = torch.func.functional_call(bound, dict(zip(names, leaves)), (*recorders, rows, depth[landmark]), strict=False)
            used = [i for i, reached in enumerate(_reached_leaves(probe, leaves)) if reached]
            del probe
            if any(len(r.records) != 1 for r in recorders):
                raise TorchsplineError(
                    "a landmark term must evaluate each trajectory exactly once (one query per row), "
                    f"got {len(recorders[0].records)} and {len(recorders[1].records)} evaluations"
                )
            records = record_a, record_b = recorders[0].records[0], recorders[1].records[0]

            def f(increment_a, increment_b, delta_depth, *deltas, rows=rows, landmark=landmark, bound=bound, records=records, used=used):
                reference = _LinearisedTrajectory(spline, records[0], increment_a)
                trajectory = _LinearisedTrajectory(spline, records[1], increment_b)
                swapped = dict(zip(names, values))
                for i, delta in zip(used, deltas):
                    swapped[names[i]] = values[i] + delta
                residual = torch.func.functional_call(
                    bound, swapped, (reference, trajectory, rows, depth[landmark] + delta_depth), strict=False
                )
                return residual, residual

            with torch.no_grad():
                inputs = (record_a.value.new_zeros(record_a.value.shape[-1]), record_b.value.new_zeros(record_b.value.shape[-1]))
                jacobians, residual = torch.func.jacfwd(f, argnums=tuple(range(3 + len(used))), has_aux=True)(
                    *inputs, zero_depth, *(zero_deltas[i] for i in used)
                )
            rows_n, d = residual.shape
            _check_one_query_per_row(rows_n, record_a.segment, record_b.segment)
            poses = [
                jacobians[0].reshape(rows_n, d, -1).to(dtype) @ record_a.d_local.reshape(rows_n, -1, order * 6),
                jacobians[1].reshape(rows_n, d, -1).to(dtype) @ record_b.d_local.reshape(rows_n, -1, order * 6),
            ]
            blocks = [j.reshape(rows_n, d, -1).to(dtype) for j in jacobians[3:]]
            depth_jacobian = jacobians[2].reshape(rows_n, d).to(dtype)
            _add_chunk(system, spline, records, poses, blocks, used, offsets, sizes, depth_jacobian, landmark, residual.to(dtype))
    system.finish()
    return system


def _add_chunk(system, spline, records, poses, blocks, used, offsets, sizes, d_depth, landmark, residual) -> None:
    """A chunk's ``n`` rows into ``system``, for either linearisation: ``poses``, the control-pose
    Jacobians ``(n, d, 6 order)`` at the two records' segments (the reference's, the row's own);
    ``blocks``, those in the globals ``used`` (indices, ``(n, d, size)`` each); ``d_depth`` ``(n, d)``;
    the rows binned by their two segments."""
    record_a, record_b = records
    n, device = residual.shape[0], residual.device
    local = torch.arange(spline.order * 6, device=device)
    columns = [record_a.segment.unsqueeze(-1) * 6 + local, record_b.segment.unsqueeze(-1) * 6 + local]
    columns += [torch.arange(offsets[i], offsets[i] + sizes[i], device=device).expand(n, -1) for i in used]
    key = record_a.segment * spline.num_knots + record_b.segment
    system.add_rows(torch.cat([*poses, *blocks], -1), torch.cat(columns, -1), d_depth, landmark, residual, key)


def _check_one_query_per_row(rows: int, segment_a: torch.Tensor, segment_b: torch.Tensor) -> None:
    if segment_a.shape != (rows,) or segment_b.shape != (rows,):
        raise TorchsplineError(
            f"a landmark term must query each trajectory once per row: {rows} rows, "
            f"queries {tuple(segment_a.shape)} and {tuple(segment_b.shape)}"
        )


def _add_closed_form(system, objective, spline, linearisation, term, rows, landmark, depth, offsets, sizes, globals_) -> bool:
    """A chunk of a landmark term's rows added to ``system`` from its closed form
    (``LandmarkTerm.linearise``), the chain rule through both trajectories' recorded output
    Jacobians and time derivatives; False (nothing added) where it has none."""
    recorders = (_RecordingTrajectory(spline, linearisation), _RecordingTrajectory(spline, linearisation))
    with torch.no_grad():
        found = term.linearise(objective, *recorders, rows, depth[landmark])
    if found is None or (found.query_time and any(r.records and r.records[0].d_time is None for r in recorders)):
        return False
    if any(len(r.records) != 1 for r in recorders):
        raise TorchsplineError(
            "a landmark term's closed form must evaluate each trajectory exactly once, "
            f"got {len(recorders[0].records)} and {len(recorders[1].records)} evaluations"
        )
    dtype, device = spline.control_tangent.dtype, spline.control_tangent.device
    record_a, record_b = recorders[0].records[0], recorders[1].records[0]
    residual = found.residual.to(dtype)
    n, d = residual.shape
    _check_one_query_per_row(n, record_a.segment, record_b.segment)
    outputs = torch.tensor(found.outputs, dtype=torch.int64, device=device)
    d_a, d_b = found.d_reference.to(dtype), found.d_observation.to(dtype)
    poses = [d_a @ record_a.d_local[:, outputs], d_b @ record_b.d_local[:, outputs]]
    direct = {id(p): j for p, j in found.parameters}
    through_time = []
    if found.query_time:  # the reference's query time, then the observation's
        for side, (d_side, record) in enumerate(((d_a, record_a), (d_b, record_b))):
            d_time = (d_side @ record.d_time[:, outputs].unsqueeze(-1)).squeeze(-1)
            through_time.append((d_time, {id(p): times[side] for p, *times in found.query_time}))
    used, blocks = global_blocks(globals_, sizes, (n, d), dtype, direct, through_time)
    _add_chunk(system, spline, (record_a, record_b), poses, blocks, used, offsets, sizes, found.d_depth.to(dtype), landmark, residual)
    return True


def landmark_levenberg_marquardt(
    objective: nn.Module,
    spline: SE3Spline | SplitSpline,
    terms: Sequence[Term],
    landmark_terms: Sequence[LandmarkTerm],
    inverse_depth: nn.Parameter,
    *,
    max_iterations: int = 30,
    tolerance: float = 1e-8,
    initial_damping: float = 1e-8,
    callback: Callable[[int, float], None] | None = None,
) -> SolverResult:
    """Minimise ``terms`` and ``landmark_terms`` over the control poses, the globals and the inverse depths.

    The globals are the parameters of ``objective`` that require grad, other than the spline's and
    ``inverse_depth``; freeze one with ``requires_grad_(False)``. Steps that raise the cost, produce
    non-finite values or leave the spline's time range are rejected and the damping raised. The inverse
    depths' steps are projected onto ``rho >= 0`` (a landmark in front of its reference camera, or at
    infinity), where a negative one's observations are not valid.

    Args:
        objective: a module holding the spline, the globals and ``inverse_depth``.
        spline: the trajectory, unbatched.
        terms: residual functions of :func:`~torchspline.solvers.lm.levenberg_marquardt` (IMU, priors).
        landmark_terms: :class:`LandmarkTerm` s (feature tracks).
        inverse_depth: the landmarks' inverse depths, ``(L,)``, updated in place.
        max_iterations: linearisations at most.
        tolerance: stop when the relative cost decrease of an accepted step is below this.
        initial_damping: damping relative to the diagonal, to start with (as
            :func:`~torchspline.solvers.lm.levenberg_marquardt`'s, whose docstring says why 1e-8).
        callback: called with (iteration, cost) after every accepted step.

    Returns:
        A :class:`~torchspline.solvers.lm.SolverResult`; the parameters are updated in place, never to a
        higher cost.

    Raises:
        ShapeError: a batched spline, or ``inverse_depth`` not of shape ``(L,)``.
    """
    if tuple(spline.batch_shape):
        raise ShapeError(f"landmark_levenberg_marquardt takes an unbatched spline, got batch shape {tuple(spline.batch_shape)}")
    if inverse_depth.ndim != 1:
        raise ShapeError(f"inverse_depth must have shape (L,), got {tuple(inverse_depth.shape)}")
    globals_ = [(name, p) for name, p in _global_parameters(objective, spline) if p is not inverse_depth]
    result = SolverResult()
    current = _total_cost(objective, spline, terms, landmark_terms, inverse_depth)
    result.cost.append(current)
    if not math.isfinite(current):
        result.reason = "the initial cost is not finite"
        return result
    damping = float(initial_damping)
    for iteration in range(max_iterations):
        result.iterations = iteration + 1
        # The last iteration's system goes first (two systems at once had been the peak, when H_xx
        # was dense: 0.94 GB each for 3 minutes at 0.1 s knots).
        system = None
        system = _linearise_landmarks(objective, spline, terms, landmark_terms, globals_, inverse_depth)
        saved = _Unknowns.saved(spline, globals_, inverse_depth)
        accepted = False
        while not accepted:
            step = system.step(damping)
            trial = math.inf
            if step is not None:
                saved.restore(*step)
                with torch.no_grad():
                    # Projected onto rho >= 0 (in front of the reference camera): a landmark near infinity
                    # (far away, or seen while the rig only turned) had been stepped below 0 by noise,
                    # where its residuals are not valid and vanish, lowering the cost: it never came
                    # back (60 % of the landmarks 0.5-1 km away: 1889 of 8309 observations lost, ATE 5.2
                    # mm; projected, 12 and 3.6 mm; a pure rotation from the start 10.9 -> 3.5 mm).
                    inverse_depth.clamp_(min=0.0)
                trial = _total_cost(objective, spline, terms, landmark_terms, inverse_depth)
            if math.isfinite(trial) and trial <= current:
                accepted = True
                break
            result.rejected += 1
            saved.restore()
            damping *= 10
            if damping > 1e10:
                result.reason = "no step decreases the cost (damping exhausted)"
                gradient = torch.cat([system.g_x, system.g_l]).abs().max()
                result.converged = bool(gradient < 1e-8 * (1 + current))
                return result
        spline.recenter_()
        decrease = (current - trial) / max(current, 1e-300)
        current = trial
        result.cost.append(current)
        damping = max(damping * 0.3, 1e-12)
        if callback is not None:
            callback(iteration, current)
        if decrease < tolerance:
            result.converged = True
            result.reason = f"relative cost decrease {decrease:.1e} below tolerance {tolerance:.0e}"
            return result
    result.reason = f"reached max_iterations = {max_iterations}"
    return result
