r"""The landmark solver's damped step by a block band and a dense border instead of a dense Cholesky.

Eliminating every landmark into the trajectory-and-globals matrix :math:`H_{xx}` makes it dense in
storage, but not in structure: the IMU and
short feature tracks couple control poses a few knots apart; what couples them far apart is a track's
reference pose (every observation of the track reads it) and the landmark of a long track (its Schur
complement fills every pair of knots that observe it). With those as unknowns of a dense border,

- the knots with a coupling ``W`` or more knots later (each far pair's earlier knot, the reference
  knots of tracks that start early),
- the landmarks whose observations span more than ``W`` knots (kept, not eliminated),
- the globals,

the other knots form a block band of width ``W``; the short landmarks are eliminated into it as before.
The band is factored by the C band Cholesky in :math:`O(K (6W)^2)` and the border's Schur complement
is dense but small. :func:`plan` picks ``W`` from the matrices' sparsity by a flop count (the C
band's flops weighted as dearer than LAPACK's), and declines where the dense Cholesky would not cost
twice as much.

On EuRoC imu_april's corners as tracks (72 s at 0.1 s knots, ``N = 4,320``) every track starts in
the first frame: the plan puts 5 knots and the 144 landmarks in the border and leaves a band of 715
knots 4 wide; a step then took 0.04-0.05 s, and the plan 0.04 s once per linearisation, where the
dense Cholesky took 1.03-1.13 s; the steps agreed to 2.7e-13 relative (docs/benchmarks.md).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .. import _native
from ._coupling import LandmarkCoupling
from ._knot_blocks import KnotBlockMatrix
from .banded import BlockBandedMatrix, block_banded_cholesky_ex, block_banded_solve_columns

__all__ = ["BandBorderPlan", "globals_columns", "plan", "step"]

# The C band solve's flops are this many times dearer than LAPACK's dense ones: on the 2-core CI VM
# it ran at 0.3-1.2 GF/s (200 knots 8 to 32 wide, 715 knots 4 wide, 2000 knots 8 wide, 8 right-hand
# sides) where the dense Cholesky of the same sizes ran at 9-39 GF/s.
_BAND_FLOP_COST = 25.0
# And the plan is taken where it costs less than this share of the dense factorisation (its own
# Python and gathers aside): on the 20 s simulated recording of examples/rolling_vs_global.py
# (1,206 columns, tracks 32 knots long) a plan at a flop ratio of 13 made fuse_tracks' steps
# slower, 3.7-4.0 s against 2.9-3.7 s.
_ADVANTAGE = 2.0
# Below this many columns the dense Cholesky takes under 0.1 s and the plan is not looked for (the
# sparsity analysis took 12-25 ms at 1,206 columns).
_MIN_COLUMNS = 2000


class BandBorderPlan(NamedTuple):
    """Which unknowns go to the band and which to the border (:func:`plan`).

    Attributes:
        num_knots: ``K``.
        width: the band's width ``W`` in blocks (block ``(k, k + m)`` for ``m < W``).
        band_knots: int64 ``(K_b,)``, increasing.
        border_columns: int64 ``(n_x,)``: the border knots' columns, then the globals'.
        long: int64 ``(L_long,)``: the landmarks kept as border unknowns.
        short: int64 ``(L_short,)``: the landmarks eliminated first.
    """

    num_knots: int
    width: int
    band_knots: torch.Tensor
    border_columns: torch.Tensor
    long: torch.Tensor
    short: torch.Tensor


def plan(
    h_xx: KnotBlockMatrix, coupling: LandmarkCoupling, num_knots: int, min_width: int, block: int = 6, widths: list[int] | None = None
) -> BandBorderPlan | None:
    """The cheapest band-and-border split of the landmark system, or None where the dense Cholesky
    is cheaper (by ``_ADVANTAGE``).

    Args:
        h_xx: ``(N, N)`` by knot blocks, ``N = block K + G``: the knots' columns first, then the globals'.
        coupling: ``H_lx`` ``(L, N)`` by rows, laid out.
        num_knots: ``K``.
        min_width: the narrowest band tried (the spline's order: the IMU terms' width).
        block: columns per knot.
        widths: the band widths tried; default ``min_width`` doubled up to ``K``.
    """
    n, k, b = h_xx.shape[0], num_knots, block
    if n < _MIN_COLUMNS:
        return None
    g = n - k * b
    pattern = h_xx.block_pattern()  # (K, K)
    first_column, last_column = coupling.column_range()  # (L,) each; (k b, -1) where unseen
    first, last = first_column // b, torch.where(last_column >= 0, last_column // b, -1)
    span = (last - first + 1).clamp(min=0)  # knots from a landmark's first to its last (0: unseen)
    dense_flops = n**3 / 3.0
    best, best_flops = None, dense_flops / _ADVANTAGE
    if widths is None:
        widths = [min_width << i for i in range(max(k // min_width, 1).bit_length())]
    for width in widths:
        border = torch.triu(pattern, diagonal=width).any(-1)  # a coupling W or more knots later
        long = span > width
        kb = k - int(border.sum())
        nb = b * (k - kb) + g + int(long.sum())
        band_flops = kb * b * (b * width) ** 2 + 2.0 * kb * b * (b * width) * (nb + 1)  # factor and solves, in C
        flops = _BAND_FLOP_COST * band_flops + 2.0 * kb * b * nb**2 + nb**3 / 3.0
        if flops < best_flops:
            best, best_flops = (width, border, long), flops
    if best is None:
        return None
    width, border, long = best
    local = torch.arange(b, device=h_xx.device)
    border_knots = border.nonzero().squeeze(-1)
    border_columns = torch.cat([(border_knots.unsqueeze(-1) * b + local).flatten(), torch.arange(k * b, n, device=h_xx.device)])
    band_knots = (~border).nonzero().squeeze(-1)
    return BandBorderPlan(k, width, band_knots, border_columns, long.nonzero().squeeze(-1), (~long).nonzero().squeeze(-1))


class _Reduced(NamedTuple):
    """The damped system with the band knots and the short landmarks eliminated (:func:`_reduce`):
    ``factor``, the Cholesky factor of the border's Schur complement ``(n_b, n_b)`` (the border
    columns, then the long landmarks); ``inverse_edge`` ``(6 K_b, n_b)`` and ``inverse_right``
    ``(6 K_b,)``, the band's solves of the edge and of the right side; ``rhs_border`` ``(n_b,)``;
    ``band_columns`` ``(6 K_b,)``; ``edge`` ``(6 K_b, n_b)``; ``h_ll_damped`` ``(L,)``."""

    factor: torch.Tensor
    inverse_edge: torch.Tensor
    inverse_right: torch.Tensor
    rhs_border: torch.Tensor
    band_columns: torch.Tensor
    edge: torch.Tensor
    h_ll_damped: torch.Tensor


def step(
    plan: BandBorderPlan,
    h_xx: KnotBlockMatrix,
    g_x: torch.Tensor,
    h_ll: torch.Tensor,
    g_l: torch.Tensor,
    coupling: LandmarkCoupling,
    damping_x: torch.Tensor,
    damping_l: torch.Tensor,
    block: int = 6,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The solution ``(δx (N,), δρ (L,))`` of the damped system ``[[H_xx + diag(damping_x), H_lxᵀ],
    [H_lx, diag(h_ll + damping_l)]] (δx, δρ) = -(g_x, g_l)`` by ``plan``; None where that matrix is
    not positive definite. The inputs are not modified."""
    reduced = _reduce(plan, h_xx, g_x, h_ll, g_l, coupling, damping_x, damping_l, block)
    if reduced is None:
        return None
    border = plan.border_columns
    y = torch.cholesky_solve((reduced.rhs_border - reduced.edge.mT @ reduced.inverse_right).unsqueeze(-1), reduced.factor).squeeze(-1)
    step_x = torch.empty_like(g_x)
    step_x[reduced.band_columns] = reduced.inverse_right - reduced.inverse_edge @ y
    step_x[border] = y[: border.numel()]
    step_l = -(g_l + coupling.matvec(step_x)) / reduced.h_ll_damped
    return step_x, step_l


def globals_columns(
    plan: BandBorderPlan,
    h_xx: KnotBlockMatrix,
    h_ll: torch.Tensor,
    coupling: LandmarkCoupling,
    damping_x: torch.Tensor,
    damping_l: torch.Tensor,
    block: int = 6,
) -> torch.Tensor | None:
    """The globals' columns of the damped system's inverse (the matrix of :func:`step`; the globals
    are its last ``G`` of the ``N`` x columns), by ``plan``: their x rows ``(N, G)`` (the landmarks'
    follow from them); None where the matrix is not positive definite."""
    n, g = h_xx.shape[0], h_xx.globals_size
    zeros_x, zeros_l = h_xx.knot_global.new_zeros(n), h_ll.new_zeros(h_ll.shape)
    reduced = _reduce(plan, h_xx, zeros_x, h_ll, zeros_l, coupling, damping_x, damping_l, block)
    if reduced is None:
        return None
    border = plan.border_columns
    first = border.numel() - g  # the border's columns end with the globals'
    unit = reduced.factor.new_zeros(reduced.factor.shape[0], g)
    unit[first : first + g] = torch.eye(g, dtype=unit.dtype, device=unit.device)
    y = torch.cholesky_solve(unit, reduced.factor)  # (n_b, G)
    columns_x = unit.new_zeros(n, g)
    columns_x[reduced.band_columns] = -reduced.inverse_edge @ y
    columns_x[border] = y[: border.numel()]
    return columns_x


def _reduce(
    plan: BandBorderPlan,
    h_xx: KnotBlockMatrix,
    g_x: torch.Tensor,
    h_ll: torch.Tensor,
    g_l: torch.Tensor,
    coupling: LandmarkCoupling,
    damping_x: torch.Tensor,
    damping_l: torch.Tensor,
    block: int,
) -> _Reduced | None:
    """The damped system of :func:`step` reduced to its border (:class:`_Reduced`); None where the band
    or the border's Schur complement is not positive definite."""
    b, k = block, plan.num_knots
    h_ll_damped = h_ll + damping_l
    short, long = plan.short, plan.long
    right = -g_x
    local = torch.arange(b, device=h_xx.device)
    band_knots, border = plan.band_knots, plan.border_columns
    band_columns = (band_knots.unsqueeze(-1) * b + local).flatten()
    kb, width = band_knots.numel(), plan.width
    # The band, the edge and the corner gathered from H_xx's knot blocks, then the short landmarks'
    # Schur complement subtracted from them: no (N, N) matrix is formed.
    band = h_xx.near.new_zeros(kb, width, b, b)
    for m in range(min(width, kb)):
        band[: kb - m, m] = h_xx.blocks(band_knots[: kb - m], band_knots[m:])
    border_knots = border[border < k * b][::b] // b
    global_rows = h_xx.knot_global[border_knots.unsqueeze(-1) * b + local].reshape(border_knots.numel() * b, h_xx.globals_size)
    edge_x = torch.cat([h_xx.knot_submatrix(band_knots, border_knots), h_xx.knot_global[band_columns]], -1)
    corner_x = torch.cat(
        [
            torch.cat([h_xx.knot_submatrix(border_knots, border_knots), global_rows], -1),
            torch.cat([global_rows.mT, h_xx.corner], -1),
        ],
        -2,
    )
    if short.numel():
        inverse = 1.0 / h_ll_damped[short]
        _subtract_short(plan, coupling, inverse, band, edge_x, corner_x, b)
        right = right + coupling.rmatvec(torch.zeros_like(g_l).index_copy_(0, short, g_l[short] * inverse))
    band[:, 0].diagonal(dim1=-2, dim2=-1).add_(damping_x[band_columns].reshape(kb, b))
    corner_x.diagonal().add_(damping_x[border])
    coupling_long = coupling.rows(long)
    edge = torch.cat([edge_x, coupling_long[:, band_columns].mT], -1)  # (6 K_b, n_b)
    corner = torch.cat(
        [
            torch.cat([corner_x, coupling_long[:, border].mT], -1),
            torch.cat([coupling_long[:, border], torch.diag(h_ll_damped[long])], -1),
        ],
        -2,
    )
    rhs_border = torch.cat([right[border], -g_l[long]])
    columns = torch.cat([edge, right[band_columns].unsqueeze(-1)], -1).reshape(kb, b, -1)
    found = _native.banded_solve(band.unsqueeze(0), columns.unsqueeze(0))
    if found is None:
        factor, ok = block_banded_cholesky_ex(BlockBandedMatrix(band))
        solved = block_banded_solve_columns(factor, columns)
    else:
        solved, ok = found[0].squeeze(0), found[1].squeeze(0)
    if not bool(ok):
        return None
    solved = solved.reshape(kb * b, -1)
    inverse_edge, inverse_right = solved[:, :-1], solved[:, -1]
    schur = corner - edge.mT @ inverse_edge
    factor, info = torch.linalg.cholesky_ex(schur)
    if int(info) != 0:
        return None
    return _Reduced(factor, inverse_edge, inverse_right, rhs_border, band_columns, edge, h_ll_damped)


def _subtract_short(
    plan: BandBorderPlan,
    coupling: LandmarkCoupling,
    weights: torch.Tensor,
    band: torch.Tensor,
    edge: torch.Tensor,
    corner: torch.Tensor,
    block: int,
) -> None:
    """Subtract the short landmarks' ``Σ_l w_l H_lx[l]ᵀ H_lx[l]`` (``weights`` ``(L_short,)``) from the
    plan's ``band`` ``(K_b, W, b, b)``, ``edge`` ``(b K_b, n_x)`` and ``corner`` ``(n_x, n_x)`` in
    place, group by group (:meth:`LandmarkCoupling.grams`). A short landmark spans at most ``W``
    knots, so its band blocks lie within the band (its knots are at most ``W - 1`` band positions
    apart)."""
    b, k, width = block, plan.num_knots, plan.width
    device = band.device
    band_slot = torch.full((k,), -1, dtype=torch.int64, device=device)
    band_slot[plan.band_knots] = torch.arange(plan.band_knots.numel(), device=device)
    border_slot = torch.full((coupling.n,), -1, dtype=torch.int64, device=device)
    border_slot[plan.border_columns] = torch.arange(plan.border_columns.numel(), device=device)
    global_columns = torch.arange(coupling.n_local, coupling.n, device=device)
    local_columns = torch.arange(b, device=device)
    blocks = band.view(-1, b, b)
    for c0, c1, gram in coupling.grams(weights, plan.short, align=b):
        knots = torch.arange(c0 // b, c1 // b, device=device)
        slots = band_slot[knots]
        inside = (slots >= 0).nonzero().squeeze(-1)  # the window's band knots
        pairs = torch.triu_indices(len(inside), len(inside), device=device)
        i, j = inside[pairs[0]], inside[pairs[1]]
        # A group's window can be wider than the band (its rows start up to _GROUP_COLUMNS apart), but
        # no row reaches across more than W knots: the pairs further apart hold zeros.
        near = slots[j] - slots[i] < width
        i, j = i[near], j[near]
        nb = len(knots)
        local = gram[: nb * b, : nb * b].reshape(nb, b, nb, b)
        blocks.index_add_(0, slots[i] * width + slots[j] - slots[i], -local[i, :, j, :])
        columns = torch.cat([torch.arange(c0, c1, device=device), global_columns])
        to_border = (border_slot[columns] >= 0).nonzero().squeeze(-1)
        to_band = (inside.unsqueeze(-1) * b + local_columns).flatten()
        band_rows = (slots[inside].unsqueeze(-1) * b + local_columns).flatten()
        border_position = border_slot[columns[to_border]]
        edge.index_put_((band_rows.unsqueeze(-1), border_position), -gram[to_band.unsqueeze(-1), to_border], accumulate=True)
        corner.index_put_((border_position.unsqueeze(-1), border_position), -gram[to_border.unsqueeze(-1), to_border], accumulate=True)
