r"""The globals' marginal covariance at a least-squares solution, from the Gauss-Newton matrix.

For whitened residuals ``r`` (each divided by its noise sigma) the Gauss-Newton matrix
:math:`H = J^\top J` of every unknown is the inverse covariance of the estimate, to first order; the
globals' block of :math:`H^{-1}` is the inverse of their Schur complement
(:func:`~torchspline.solvers.banded.schur_complement_ex`), which the band of control poses leaves
``G x G``. This is the formal uncertainty: it is as good as the sigmas and the noise model (white,
independent residuals), and a real recording's correlated errors (vibration, unmodelled distortion)
make it optimistic.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from ..errors import ShapeError
from ..lie import hat_so3, right_jacobian_se3
from ..spline import SE3Spline, SplitSpline
from ._system import Term, _global_parameters, _linearise
from .banded import BlockBandedMatrix, cholesky_or_identity, schur_complement_ex
from .landmarks import LandmarkTerm, _linearise_landmarks, _Unknowns

__all__ = ["TRANSLATION_AND_YAW", "GlobalCovariance", "global_covariance", "landmark_global_covariance", "pose_standard_deviations"]


@dataclass
class GlobalCovariance:
    """The marginal covariance of the globals, in the solver's parameterisation.

    Attributes:
        matrix: ``(*B, G, G)``, the globals flattened in :attr:`names` order; a global that no
            residual reads has infinite variance and no covariance with the others.
        names: the globals' parameter names in ``objective`` (``named_parameters`` order).
        parameters: the globals themselves, in the same order (for :meth:`block` by parameter).
        shapes: each global's shape without the batch dims.
        ok: ``(*B,)``, False where the Gauss-Newton matrix was not positive definite, to the factorisation's
            precision (a global the data cannot tell from the trajectory or another global): the matrix is
            then NaN.
    """

    matrix: torch.Tensor
    names: list[str]
    parameters: list[nn.Parameter]
    shapes: list[torch.Size]
    ok: torch.Tensor

    def _index(self, key: str | nn.Parameter) -> int:
        if isinstance(key, str):
            if key in self.names:
                return self.names.index(key)
        else:
            for i, parameter in enumerate(self.parameters):
                if parameter is key:
                    return i
        got = repr(key) if isinstance(key, str) else "a parameter that is none of them"
        raise KeyError(f"expected one of the globals {self.names} (a name or the parameter), got {got}")

    def block(self, key: str | nn.Parameter) -> torch.Tensor:
        """The covariance of one global, by name or the parameter itself, with itself: ``(*B, n, n)``
        with ``n`` its number of entries.

        Raises:
            KeyError: ``key`` is not a global of the solve.
        """
        i = self._index(key)
        start = sum(shape.numel() for shape in self.shapes[:i])
        stop = start + self.shapes[i].numel()
        return self.matrix[..., start:stop, start:stop]

    def standard_deviation(self, key: str | nn.Parameter) -> torch.Tensor:
        """One global's marginal standard deviations (by name or the parameter), ``(*B, *shape)``, in its
        own units."""
        block = self.block(key)
        return block.diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt().reshape((*block.shape[:-2], *self.shapes[self._index(key)]))


def global_covariance(objective: nn.Module, spline: SE3Spline | SplitSpline, terms: Sequence[Term]) -> GlobalCovariance:
    """The globals' marginal covariance at the current state (a solution of
    :func:`~torchspline.solvers.levenberg_marquardt` with the same ``objective``, ``spline`` and
    ``terms``), the control poses marginalised.

    Control poses no residual reaches (a padded sequence's, a spline's unobserved ends) are held
    (unit diagonal, no coupling), as the solver's damping holds them.

    Args:
        objective: a module holding the spline and every global parameter (those that require grad).
        spline: the trajectory, batch shape ``B`` (may be empty).
        terms: the solver's residual functions, whitened.

    Returns:
        A :class:`GlobalCovariance`.
    """
    globals_ = _global_parameters(objective, spline)
    nb = len(spline.batch_shape)
    band, border, corner, _, _, _ = _linearise(objective, spline, terms, globals_)
    held = BlockBandedMatrix(band.band.clone())
    held.add_diagonal((band.diagonal() <= 0).to(band.band.dtype))
    unread = corner.diagonal(dim1=-2, dim2=-1) <= 0  # (*B, G)
    corner = corner + torch.diag_embed(unread.to(corner.dtype))
    schur, ok = schur_complement_ex(held, border, corner)
    # By its Cholesky factor, which fails where the Schur complement is not positive definite: a global
    # the data cannot determine (an offset a spline translation absorbs) had come back from a plain
    # inverse with negative variances, clamped to a standard deviation of 0.
    factor, factored = cholesky_or_identity(schur)
    return _covariance(torch.cholesky_inverse(factor), ok & factored, unread, globals_, nb)


def _covariance(matrix: torch.Tensor, ok: torch.Tensor, unread: torch.Tensor, globals_, nb: int) -> GlobalCovariance:
    """The :class:`GlobalCovariance` of ``matrix`` ``(*B, G, G)``: NaN where not ``ok`` ``(*B,)`` or not
    finite, and for the ``unread`` ``(*B, G)`` globals an infinite variance without covariances."""
    ok = ok & torch.isfinite(matrix).flatten(-2).all(-1)
    matrix = torch.where(ok[..., None, None], matrix, torch.full_like(matrix, float("nan")))
    pair = unread.unsqueeze(-1) | unread.unsqueeze(-2)
    matrix = torch.where(pair, torch.zeros_like(matrix), matrix)
    matrix = matrix + torch.diag_embed(torch.where(unread, torch.inf, 0.0).to(matrix.dtype))
    return GlobalCovariance(
        matrix=matrix,
        names=[name for name, _ in globals_],
        parameters=[p for _, p in globals_],
        shapes=[p.shape[nb:] for _, p in globals_],
        ok=ok,
    )


# The tangent entries of a control pose (left perturbation [upsilon, omega]) along which visual-inertial
# data with gravity along the world's z leave the trajectory and its landmarks free: a translation and a
# turn about z.
TRANSLATION_AND_YAW = (0, 1, 2, 5)
# The central differences of the rows along each global's column of the inverse move that global by
# this fraction of its standard deviation.
_DIFFERENCE_STEP = 1e-3


def landmark_global_covariance(
    objective: nn.Module,
    spline: SE3Spline | SplitSpline,
    terms: Sequence[Term],
    landmark_terms: Sequence[LandmarkTerm],
    inverse_depth: nn.Parameter,
    *,
    gauge: Sequence[int] = TRANSLATION_AND_YAW,
    reference_jacobians: Sequence[torch.Tensor] | None = None,
) -> GlobalCovariance:
    r"""The globals' marginal covariance at a solution of
    :func:`~torchspline.solvers.landmarks.landmark_levenberg_marquardt` (the same arguments), the
    control poses and the landmarks' inverse depths marginalised.

    Visual-inertial data leave a gauge (the trajectory and its landmarks translated, or turned about
    gravity, fit as well), which no global moves along: ``gauge``'s entries of the first observed control
    pose are held, one coordinate per direction of the gauge, so the globals' block is the same as
    with any other choice of the gauge (the Gauss-Newton matrix's pseudo-inverse's). Control poses and
    landmarks nothing observes are held too. ``ok`` is False where the held matrix is not positive
    definite (a global the data cannot determine, another gauge than ``gauge``).

    An inverse depth hangs its landmark on a reference measurement (a track's reference ray) that the
    solve takes as exact; its noise is shared by every observation of the landmark, and the estimate's
    covariance is then the sandwich :math:`H^{-1} J^\top (I + A A^\top) J H^{-1}` rather than
    :math:`H^{-1}`, with :math:`A` the rows' derivatives in the reference measurements. Given
    ``reference_jacobians``, its globals' block is returned: :math:`(H^{-1})_{gg} + \sum_l B_l^\top B_l`
    with :math:`B_l = \sum_{i \in l} A_i^\top J_i Z` (``Z`` the globals' columns of :math:`H^{-1}`; each
    :math:`J_i Z` by central differences of the rows, moving one global by 1e-3 of its standard
    deviation). Four simulated 5 s fusions refined from a perturbed start (tests/test_fuse.py): the
    errors of ``T_cam_imu``, the time shift and the line delay were 0.85 of these standard deviations
    (RMS over 32), and 2.8 of :math:`H^{-1}`'s; with the references made exact, 1.1 of
    :math:`H^{-1}`'s (two of them).

    Args:
        objective, spline, terms, landmark_terms, inverse_depth: as for the solver (unbatched).
        gauge: the tangent entries of a control pose that the data leave free (default: the
            translation and the turn about z, for gravity along the world's z held fixed).
        reference_jacobians: optional, one per landmark term, ``(R, d, m)``: each row's whitened
            residual's derivative in its landmark's ``m`` reference measurements, per unit of their noise
            sigma (independent, zero-mean).

    Returns:
        A :class:`GlobalCovariance` without batch dims.

    Raises:
        ShapeError: ``reference_jacobians`` not one ``(R, d, m)`` tensor per landmark term.
    """
    globals_ = [(name, p) for name, p in _global_parameters(objective, spline) if p is not inverse_depth]
    if reference_jacobians is not None and len(reference_jacobians) != len(landmark_terms):
        raise ShapeError(f"expected one reference Jacobian per landmark term ({len(landmark_terms)}), got {len(reference_jacobians)}")
    system = _linearise_landmarks(objective, spline, terms, landmark_terms, globals_, inverse_depth)
    g = system.h_xx.globals_size
    unread = system.h_xx.corner.diagonal() <= 0
    found = system.globals_columns(*_holds(system, gauge))
    if found is None:
        matrix = torch.full((g, g), float("nan"), dtype=system.g_x.dtype, device=system.g_x.device)
    else:
        matrix = found[0][found[0].shape[0] - g :]  # the globals' rows ([-g:] would take them all for g = 0)
    if found is not None and reference_jacobians is not None and g > 0:
        for term, jacobian in zip(landmark_terms, reference_jacobians):
            if jacobian.ndim != 3 or jacobian.shape[0] != len(term.landmark):
                raise ShapeError(f"expected a reference Jacobian of shape ({len(term.landmark)}, d, m), got {tuple(jacobian.shape)}")
            rows = _row_differences(objective, spline, globals_, inverse_depth, term, *found, unread, jacobian.shape[1])  # (R, d, G)
            if rows.shape[1] != jacobian.shape[1]:
                expected = f"({rows.shape[0]}, {rows.shape[1]}, m)"
                raise ShapeError(f"expected a reference Jacobian of shape {expected}, got {tuple(jacobian.shape)}")
            per_row = jacobian.to(rows.dtype).mT @ rows  # (R, m, G)
            shared = per_row.new_zeros(inverse_depth.shape[0], *per_row.shape[1:]).index_add_(0, term.landmark, per_row)
            matrix = matrix + torch.einsum("lmi,lmj->ij", shared, shared)
    return _covariance(matrix, torch.tensor(found is not None, device=matrix.device), unread, globals_, 0)


def _holds(system, gauge: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """What :func:`landmark_global_covariance` adds to the diagonals, ``(N,)`` and ``(L,)``: 1 where
    nothing observes a direction, and ``gauge``'s entries of the first observed control pose held by
    its block's largest diagonal entry (a scale the factorisation keeps well conditioned)."""
    diagonal_x, diagonal_l = system.h_xx.diagonal(), system.h_ll
    hold_x, hold_l = (diagonal_x <= 0).to(diagonal_x.dtype), (diagonal_l <= 0).to(diagonal_l.dtype)
    knots = diagonal_x[: 6 * system.knots[0]].reshape(-1, 6)
    observed = (knots > 0).all(-1).nonzero()
    if observed.numel() and len(gauge):
        first = int(observed[0, 0])
        hold_x[6 * first + torch.tensor(list(gauge), device=hold_x.device)] += knots[first].max()
    return hold_x, hold_l


def _row_differences(objective, spline, globals_, inverse_depth, term, columns_x, columns_l, unread, d) -> torch.Tensor:
    """``J_i Z`` ``(R, d, G)`` of a landmark term's rows: their differences along each of the globals'
    columns of the inverse (``columns_x`` ``(N, G)``, ``columns_l`` ``(L, G)``), scaled to move that
    global by ``_DIFFERENCE_STEP`` of its standard deviation; zero for an unread global (``d``: the rows'
    size, for when every global is). Central, but one-sided for a row whose landmark one side would
    move below an inverse depth of 0, where its residual is not valid (the solver holds landmarks near
    infinity at 0). The parameters are restored."""
    g = columns_x.shape[-1]
    saved = _Unknowns.saved(spline, globals_, inverse_depth)
    rows = torch.arange(len(term.landmark), device=term.landmark.device)

    def rows_at(step_x: torch.Tensor | None = None, step_l: torch.Tensor | None = None) -> torch.Tensor:
        saved.restore(step_x, step_l)
        with torch.no_grad():
            return term.residual(objective, spline, spline, rows, inverse_depth[term.landmark])

    found = []
    try:
        at_solution = rows_at()
        for j in range(g):
            variance = float(columns_x[-g + j, j])
            if bool(unread[j]) or not variance > 0:
                found.append(None)
                continue
            step = _DIFFERENCE_STEP / variance**0.5
            move_x, move_l = step * columns_x[:, j], step * columns_l[:, j]
            plus, minus = rows_at(move_x, move_l), rows_at(-move_x, -move_l)
            below_minus = (saved.depth - move_l < 0)[term.landmark].unsqueeze(-1)
            below_plus = (saved.depth + move_l < 0)[term.landmark].unsqueeze(-1)
            one_sided = torch.where(below_minus, plus - at_solution, at_solution - minus) / step
            found.append(torch.where(below_minus | below_plus, one_sided, (plus - minus) / (2 * step)))
    finally:
        saved.restore()
    shape = next((f.shape for f in found if f is not None), (len(rows), d))
    return torch.stack([f if f is not None else columns_x.new_zeros(shape) for f in found], -1).to(columns_x.dtype)


def pose_standard_deviations(block: torch.Tensor, tangent: torch.Tensor, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The standard deviations of a pose held as ``pose = exp(tangent) @ reference`` (torchspline's left
    perturbation, :func:`~torchspline.lie.left_perturb_parts`) from its tangent's covariance.

    A change ``d`` of the tangent moves the pose by ``exp(J_l(tangent) d)`` on the left; a left
    perturbation ``[upsilon, omega]`` turns it about the axes of its frame by ``omega`` and moves its
    translation ``p`` by ``upsilon - [p]x omega``.

    Args:
        block: the tangent's covariance, ``(..., 6, 6)`` (:meth:`GlobalCovariance.block`).
        tangent: its current value, ``(..., 6)``.
        pose: the pose, ``(..., 4, 4)``.

    Returns:
        ``(rotation (..., 3), translation (..., 3))``: radians about each axis, and of each coordinate of
        the translation, in the pose's units.
    """
    left = right_jacobian_se3(-tangent.to(block.dtype))  # J_l(tangent)
    moved = left @ block @ left.mT
    eye = torch.eye(3, dtype=block.dtype, device=block.device).expand(*pose.shape[:-2], 3, 3)
    moves = torch.cat([eye, -hat_so3(pose[..., :3, 3].to(block.dtype))], dim=-1)  # (..., 3, 6)
    rotation = moved[..., 3:, 3:].diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt()
    translation = (moves @ moved @ moves.mT).diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt()
    return rotation, translation
