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

from ..lie import hat_so3, right_jacobian_se3
from ..spline import SE3Spline, SplitSpline
from ._system import Term, _global_parameters, _linearise
from .banded import BlockBandedMatrix, cholesky_or_identity, schur_complement_ex

__all__ = ["GlobalCovariance", "global_covariance", "pose_standard_deviations"]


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
    matrix = torch.cholesky_inverse(factor)
    ok = ok & factored & torch.isfinite(matrix).flatten(-2).all(-1)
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
