r"""Uniform B-spline blending matrices and their time derivatives.

For a uniform B-spline of order :math:`N` (degree :math:`N-1`), the basis values of segment-local time
:math:`u \in [0, 1]` are :math:`B(u) = M\,[1, u, \dots, u^{N-1}]^\top` (Qin, "General matrix
representations for B-splines", 2000), with

.. math:: M_{j,n} = \frac{\binom{N-1}{n}}{(N-1)!} \sum_{s=j}^{N-1} (-1)^{s-j}\binom{N}{s-j}(N-1-s)^{N-1-n}.

The cumulative form :math:`\tilde M_{j} = \sum_{s \ge j} M_{s}` gives :math:`\tilde B_j(u)`, with
:math:`\tilde B_0 \equiv 1`; for :math:`N = 4` it is Spline Fusion's
:math:`C = \frac16 \left[\begin{smallmatrix}6&0&0&0\\5&3&-3&1\\1&3&3&-2\\0&0&0&1\end{smallmatrix}\right]`.
"""

from __future__ import annotations

import math
from fractions import Fraction
from functools import cache

import torch

from .errors import ShapeError

__all__ = ["blending_matrix", "blending_rows", "basis_polynomials", "check_order"]

Rows = tuple[tuple[float, ...], ...]


def check_order(order: object) -> None:
    """A :class:`~torchspline.errors.ShapeError` unless ``order`` is an int >= 2 (a bool is not)."""
    if isinstance(order, bool) or not isinstance(order, int) or order < 2:
        raise ShapeError(f"order must be an int >= 2, got {order!r}")


@cache
def blending_rows(order: int, cumulative: bool) -> Rows:
    """The blending matrix as nested tuples of floats (see :func:`blending_matrix`).

    Example:
        >>> blending_rows(2, True)
        ((1.0, 0.0), (0.0, 1.0))
    """
    check_order(order)
    # Integer arithmetic, divided once at the end, so every entry is the correctly rounded rational.
    n = order
    m = [[0] * n for _ in range(n)]
    for j in range(n):
        for power in range(n):
            total = sum((-1) ** (s - j) * math.comb(n, s - j) * (n - 1 - s) ** (n - 1 - power) for s in range(j, n))
            m[j][power] = math.comb(n - 1, n - 1 - power) * total
    if cumulative:
        for j in range(n - 2, -1, -1):
            m[j] = [a + b for a, b in zip(m[j], m[j + 1])]
    return tuple(tuple(float(Fraction(x, math.factorial(n - 1))) for x in row) for row in m)


def blending_matrix(
    order: int, cumulative: bool = True, *, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
) -> torch.Tensor:
    """The blending matrix of a uniform B-spline.

    Args:
        order: spline order N >= 2 (4 for cubic).
        cumulative: the cumulative matrix (rows are the :math:`\\tilde B_j`) or the ordinary one.
        dtype: dtype of the result.
        device: device of the result.

    Returns:
        shape ``(N, N)``; row ``j`` holds the polynomial coefficients (powers 0 … N-1 of u) of basis ``j``.

    Example:
        >>> (6 * blending_matrix(4)).round().int()
        tensor([[ 6,  0,  0,  0],
                [ 5,  3, -3,  1],
                [ 1,  3,  3, -2],
                [ 0,  0,  0,  1]], dtype=torch.int32)
    """
    return torch.tensor(blending_rows(order, cumulative), dtype=dtype, device=device)


def basis_polynomials(u: torch.Tensor, rows: Rows, derivative: int, first: int = 1) -> list[torch.Tensor]:
    """The ``derivative``-th u-derivative of the basis polynomials ``rows[first:]``, by Horner's scheme.

    Args:
        u: segment-local times, any shape.
        rows: a blending matrix from :func:`blending_rows`.
        derivative: 0, 1, 2, … (zero polynomials once it reaches the order).
        first: the first row to evaluate (1 skips the cumulative basis 0, which is identically 1).

    Returns:
        One tensor of u's shape per row.

    Example:
        >>> u = torch.tensor(0.0, dtype=torch.float64)
        >>> [round(b.item(), 6) for b in basis_polynomials(u, blending_rows(4, True), 0)]
        [0.833333, 0.166667, 0.0]
    """
    out = []
    for row in rows[first:]:
        coefficients = [c * math.perm(n, derivative) for n, c in enumerate(row)][derivative:]
        if not coefficients:  # derivative >= order: the polynomial is gone
            out.append(torch.zeros_like(u))
            continue
        value = torch.full_like(u, coefficients[-1])
        for c in reversed(coefficients[:-1]):
            value = value * u + c
        out.append(value)
    return out
