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
from .errors import ShapeError

__all__ = ["Alignment", "align_positions", "associate"]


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
        ShapeError: shapes other than ``(N, 3)`` twice, fewer than 3 positions, or a non-finite one.

    Example:
        >>> truth = torch.randn(20, 3, dtype=torch.float64)
        >>> turned = truth @ torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64).T + 5.0
        >>> round(align_positions(turned, truth).rms_m, 12)
        0.0
    """
    n = check_shape(estimate, "estimate", ("N", 3), minimum={"N": 3})["N"]
    check_shape(truth, "truth", (n, 3))
    for name, positions in (("estimate", estimate), ("truth", truth)):
        if not bool(torch.isfinite(positions).all()):
            row = int((~torch.isfinite(positions)).any(-1).nonzero()[0])
            raise ShapeError(f"{name} must hold finite positions, got a non-finite one in row {row}")
    mean_e, mean_t = estimate.mean(0), truth.mean(0)
    u, _, vt = torch.linalg.svd((truth - mean_t).T @ (estimate - mean_e))
    d = torch.ones(3, dtype=estimate.dtype, device=estimate.device)
    d[2] = torch.sign(torch.det(u @ vt))  # a rotation, not a reflection
    rotation = u @ torch.diag(d) @ vt
    translation = mean_t - rotation @ mean_e
    errors = (estimate @ rotation.T + translation - truth).norm(dim=-1)
    return Alignment(rotation, translation, float(errors.detach().square().mean().sqrt()), errors)


def associate(t_a_ns: torch.Tensor, t_b_ns: torch.Tensor, max_difference_ns: int = 10_000_000) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairs of timestamps of two trajectories: each of ``a`` with the nearest of ``b`` within
    ``max_difference_ns`` (10 ms by default, as ``evo``'s ``--t_max_diff``).

    Args:
        t_a_ns: int64 nanoseconds, ``(N,)``.
        t_b_ns: int64 nanoseconds, ``(M,)``, increasing.
        max_difference_ns: the largest time difference of a pair.

    Returns:
        ``(index_a, index_b)``, int64 ``(P,)`` each.

    Raises:
        ShapeError: times that are not int64 ``(N,)`` and ``(M,)``, or ``t_b_ns`` not strictly increasing.

    Example:
        >>> a = torch.tensor([0, 100, 205, 999], dtype=torch.int64)
        >>> associate(a, torch.tensor([1, 99, 200], dtype=torch.int64), max_difference_ns=10)
        (tensor([0, 1, 2]), tensor([0, 1, 2]))
    """
    check_shape(t_a_ns, "t_a_ns", ("N",), floating=False)
    check_shape(t_b_ns, "t_b_ns", ("M",), floating=False)
    for name, t in (("t_a_ns", t_a_ns), ("t_b_ns", t_b_ns)):
        if t.dtype != torch.int64:  # float seconds would pass every 10 ms "ns" limit
            raise ShapeError(f"{name} must be int64 nanoseconds, got dtype {t.dtype}")
    if not bool((t_b_ns[1:] > t_b_ns[:-1]).all()):
        raise ShapeError("t_b_ns must strictly increase (the search for the nearest stamp assumes it)")
    if t_b_ns.numel() == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=t_a_ns.device)
        return empty, empty
    after = torch.searchsorted(t_b_ns, t_a_ns).clamp(max=len(t_b_ns) - 1)
    before = (after - 1).clamp(min=0)
    nearest = torch.where((t_b_ns[after] - t_a_ns).abs() < (t_b_ns[before] - t_a_ns).abs(), after, before)
    close = (t_b_ns[nearest] - t_a_ns).abs() <= max_difference_ns
    return torch.nonzero(close).squeeze(-1), nearest[close]
