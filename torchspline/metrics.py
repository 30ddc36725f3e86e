r"""Trajectory error after alignment, as ``evo_ape`` reports it.

The absolute trajectory error (ATE) of estimated positions :math:`p_i` against true ones :math:`q_i`
is the RMS of :math:`|R p_i + t - q_i|` after the rigid motion :math:`(R, t)` that minimises it
(Umeyama, "Least-squares estimation of transformation parameters between two point patterns", PAMI
1991, without scale; ``evo_ape tum truth.txt estimate.txt --align``): visual-inertial estimates are
defined up to such a motion, a yaw and a translation in principle.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ._validation import check_shape

__all__ = ["Alignment", "align_positions"]


class Alignment(NamedTuple):
    """An SE(3) alignment and the error left.

    Attributes:
        rotation: ``(3, 3)``, applied to the estimate.
        translation: ``(3,)``.
        rms_m: the absolute trajectory error, RMS over the positions, metres.
        errors_m: each position's error after alignment, ``(N,)``.
    """

    rotation: torch.Tensor
    translation: torch.Tensor
    rms_m: float
    errors_m: torch.Tensor


def align_positions(estimate: torch.Tensor, truth: torch.Tensor) -> Alignment:
    """The rigid motion that best maps estimated positions onto true ones, and the ATE left.

    Args:
        estimate: ``(N, 3)`` positions, metres.
        truth: ``(N, 3)``, at the same times.

    Returns:
        An :class:`Alignment`.

    Raises:
        ShapeError: shapes other than ``(N, 3)`` twice, or fewer than 3 positions.

    Example:
        >>> truth = torch.randn(20, 3, dtype=torch.float64)
        >>> turned = truth @ torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64).T + 5.0
        >>> round(align_positions(turned, truth).rms_m, 12)
        0.0
    """
    n = check_shape(estimate, "estimate", ("N", 3), minimum={"N": 3})["N"]
    check_shape(truth, "truth", (n, 3))
    mean_e, mean_t = estimate.mean(0), truth.mean(0)
    u, _, vt = torch.linalg.svd((truth - mean_t).T @ (estimate - mean_e))
    d = torch.ones(3, dtype=estimate.dtype, device=estimate.device)
    d[2] = torch.sign(torch.det(u @ vt))  # a rotation, not a reflection
    rotation = u @ torch.diag(d) @ vt
    translation = mean_t - rotation @ mean_e
    errors = (estimate @ rotation.T + translation - truth).norm(dim=-1)
    return Alignment(rotation, translation, float(errors.square().mean().sqrt()), errors)
