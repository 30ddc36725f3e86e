r"""Symmetric positive-definite block-banded systems: assembly, Cholesky factorisation and solves.

A spline residual at a time in segment ``s`` touches only control points ``s … s + order - 1``, so the
Gauss-Newton matrix :math:`J^\top J` of a spline fit is block-banded with ``order`` blocks on and
above the diagonal. Its Cholesky factor keeps the band, so a solve costs
:math:`O(K\,W^2 b^3)` for ``K`` blocks of size ``b`` and bandwidth ``W`` instead of the dense
:math:`O((K b)^3)`. Leading batch dims are solved together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .._validation import check_shape

__all__ = [
    "BlockBandedMatrix",
    "SegmentBins",
    "block_banded_cholesky",
    "block_banded_cholesky_ex",
    "block_banded_solve",
    "bordered_solve",
    "bordered_solve_ex",
]


@dataclass
class BlockBandedMatrix:
    """Upper block band of a symmetric matrix.

    Attributes:
        band: ``(..., K, W, b, b)``; ``band[..., k, m]`` is the block at block-row ``k``, block-column
            ``k + m`` (entries with ``k + m >= K`` are ignored).
    """

    band: torch.Tensor

    @classmethod
    def zeros(
        cls,
        batch: tuple[int, ...],
        num_blocks: int,
        width: int,
        block: int,
        *,
        dtype: torch.dtype,
        device: torch.device | str | None = None,
    ) -> BlockBandedMatrix:
        """An all-zero band of shape ``(*batch, num_blocks, width, block, block)``."""
        return cls(torch.zeros(*batch, num_blocks, width, block, block, dtype=dtype, device=device))

    def add_local(self, start: torch.Tensor, local: torch.Tensor) -> None:
        """Add dense local matrices whose block rows and columns are ``start … start + W - 1``.

        Args:
            start: int64 first block index of each local matrix, ``(..., M)``.
            local: ``(..., M, W * b, W * b)`` symmetric local matrices (e.g. ``J_i^T J_i``).
        """
        *batch, k, _, _, _ = self.band.shape
        sequence = torch.arange(math.prod(batch), device=start.device).reshape(*batch, 1)
        self.add_local_flat((start + sequence * k).flatten(), local.flatten(0, -3))

    def add_local_flat(self, start: torch.Tensor, local: torch.Tensor) -> None:
        """:meth:`add_local` with the batch flattened into the block index: ``start`` ``(N,)`` counts
        blocks of all sequences in order (sequence ``i``'s block ``j`` is ``i * K + j``), ``local``
        ``(N, W * b, W * b)``."""
        w, b = self.band.shape[-3], self.band.shape[-1]
        blocks = local.unflatten(-1, (w, b)).unflatten(-3, (w, b)).transpose(-3, -2)  # (N, W, W, b, b)
        rows, cols = torch.triu_indices(w, w, device=local.device)
        flat_index = (start.unsqueeze(-1) + rows) * w + (cols - rows)  # (N, P)
        target = self.band.view(-1, b, b)  # in place: a view, so the band must be contiguous
        target.index_add_(0, flat_index.flatten(), blocks[:, rows, cols].reshape(-1, b, b))

    def add_diagonal(self, value: torch.Tensor | float) -> None:
        """Add ``value`` (broadcast to ``(..., K, b)``) to the diagonal."""
        diag = self.band[..., 0, :, :].diagonal(dim1=-2, dim2=-1)
        diag += value

    def diagonal(self) -> torch.Tensor:
        """The diagonal, ``(..., K, b)``."""
        return self.band[..., 0, :, :].diagonal(dim1=-2, dim2=-1)

    def matvec(self, x: torch.Tensor) -> torch.Tensor:
        """``H x`` for ``x`` of shape ``(..., K, b)``."""
        *_, k, w, b, _ = self.band.shape
        out = torch.zeros_like(x)
        for m in range(w):
            upper = self.band[..., : k - m, m, :, :]  # blocks (i, i + m)
            out[..., : k - m, :] += (upper @ x[..., m:, :].unsqueeze(-1)).squeeze(-1)
            if m:
                out[..., m:, :] += (upper.mT @ x[..., : k - m, :].unsqueeze(-1)).squeeze(-1)
        return out

    def to_dense(self) -> torch.Tensor:
        """The full symmetric matrix, ``(..., K b, K b)`` (for tests and small problems)."""
        *batch, k, w, b, _ = self.band.shape
        dense = torch.zeros(*batch, k * b, k * b, dtype=self.band.dtype, device=self.band.device)
        for row in range(k):
            for m in range(min(w, k - row)):
                block = self.band[..., row, m, :, :]
                col = row + m
                dense[..., row * b : (row + 1) * b, col * b : (col + 1) * b] = block
                if m:
                    dense[..., col * b : (col + 1) * b, row * b : (row + 1) * b] = block.mT
        return dense


class SegmentBins:
    """Residual rows grouped by the segment (first block) they touch, for sums over rows such as
    ``J^T J``, ``J^T J_g`` and ``J^T r``: each bin holds up to ``capacity`` rows of one segment
    (padded with zero rows), so that a sum is one batched matrix product per bin, added to the band
    once per bin (:meth:`BlockBandedMatrix.add_local_flat`). Forming the ``(W b)^2`` products row
    by row and scattering them instead took 0.8 GB and about half the time of a linearisation of
    EuRoC imu_april's 179,524 corners (docs/benchmarks.md).

    Args:
        segment: each row's segment, ``(M,)`` int64, counting the segments of all sequences in order.
        num_segments: how many there are.

    Attributes:
        table: ``(bins, capacity)`` int64, the rows in each bin; ``M`` (one past the last row) pads.
        segment: ``(bins,)`` int64, each bin's segment.
    """

    def __init__(self, segment: torch.Tensor, num_segments: int) -> None:
        rows = segment.numel()
        by_segment = torch.argsort(segment, stable=True)
        sorted_segment = segment[by_segment]
        counts = torch.bincount(sorted_segment, minlength=num_segments)
        # Bins sized to the mean occupied segment: at most twice the rows, whatever the distribution.
        occupied = max(int((counts > 0).sum()), 1)
        capacity = max(1, -(-rows // occupied))
        bins_per_segment = -(-counts // capacity)
        first_bin = torch.cumsum(bins_per_segment, 0) - bins_per_segment
        rank = torch.arange(rows, device=segment.device) - (torch.cumsum(counts, 0) - counts)[sorted_segment]
        total = int(bins_per_segment.sum())
        self.table = torch.full((total * capacity,), rows, dtype=torch.int64, device=segment.device)
        self.table[(first_bin[sorted_segment] + rank // capacity) * capacity + rank % capacity] = by_segment
        self.table = self.table.reshape(total, capacity)
        self.segment = torch.repeat_interleave(torch.arange(num_segments, device=segment.device), bins_per_segment)

    def gather(self, values: torch.Tensor) -> torch.Tensor:
        """Per-row ``values`` ``(M, ...)`` in bins, ``(bins, capacity, ...)``, zero where padded."""
        return torch.cat([values, values.new_zeros(1, *values.shape[1:])])[self.table]


def block_banded_cholesky(matrix: BlockBandedMatrix) -> torch.Tensor:
    """Lower Cholesky factor of a symmetric positive-definite block-banded matrix.

    Args:
        matrix: the upper band, ``(..., K, W, b, b)``.

    Returns:
        ``(..., K, W, b, b)`` with ``[..., k, m]`` the factor's block at row ``k``, column ``k - m``.

    Raises:
        torch.linalg.LinAlgError: when the matrix is not positive definite.
    """
    factor, ok = block_banded_cholesky_ex(matrix)
    if not bool(ok.all()):
        raise torch.linalg.LinAlgError("block_banded_cholesky: the matrix is not positive definite")
    return factor


def block_banded_cholesky_ex(matrix: BlockBandedMatrix) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`block_banded_cholesky` that reports failure per batch element instead of raising.

    Batch elements never mix, so a matrix that is not positive definite spoils only its own factor.

    Args:
        matrix: the upper band, ``(..., K, W, b, b)``.

    Returns:
        ``(factor (..., K, W, b, b), ok (...))``: ``ok`` is False where the matrix is not positive
        definite (that element's factor is then meaningless).
    """
    band = matrix.band
    check_shape(band, "band", ("...", "K", "W", "b", "b"))
    *batch, k_total, w, _, _ = band.shape
    ok = torch.ones(batch, dtype=torch.bool, device=band.device)
    factor = [[None] * w for _ in range(k_total)]
    for k in range(k_total):
        schur = band[..., k, 0, :, :]
        for m in range(1, min(w, k + 1)):
            lkm = factor[k][m]
            schur = schur - lkm @ lkm.mT
        diag, info = torch.linalg.cholesky_ex(schur)
        ok = ok & (info == 0)
        factor[k][0] = diag
        for m in range(1, min(w, k_total - k)):
            # L[k+m, k] = (H[k+m, k] - sum_i L[k+m, k-i] L[k, k-i]^T) L[k, k]^-T
            block = band[..., k, m, :, :].mT
            for i in range(1, w - m):
                if k - i < 0:
                    break
                block = block - factor[k + m][m + i] @ factor[k][i].mT
            factor[k + m][m] = torch.linalg.solve_triangular(diag, block.mT, upper=False).mT
    zero = torch.zeros_like(band[..., 0, 0, :, :])
    return torch.stack([torch.stack([b if b is not None else zero for b in row], dim=-3) for row in factor], dim=-4), ok


def block_banded_solve(factor: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve ``H x = rhs`` given the factor from :func:`block_banded_cholesky`.

    Args:
        factor: ``(..., K, W, b, b)``.
        rhs: ``(..., K, b)``.

    Returns:
        ``x``, shape ``(..., K, b)``.
    """
    *_, k_total, w, b, _ = factor.shape
    check_shape(rhs, "rhs", ("...", k_total, b))
    y: list[torch.Tensor] = []
    for k in range(k_total):
        acc = rhs[..., k, :]
        for m in range(1, min(w, k + 1)):
            acc = acc - (factor[..., k, m, :, :] @ y[k - m].unsqueeze(-1)).squeeze(-1)
        y.append(torch.linalg.solve_triangular(factor[..., k, 0, :, :], acc.unsqueeze(-1), upper=False).squeeze(-1))
    x: list[torch.Tensor | None] = [None] * k_total
    for k in range(k_total - 1, -1, -1):
        acc = y[k]
        for m in range(1, min(w, k_total - k)):
            acc = acc - (factor[..., k + m, m, :, :].mT @ x[k + m].unsqueeze(-1)).squeeze(-1)  # type: ignore[union-attr]
        x[k] = torch.linalg.solve_triangular(factor[..., k, 0, :, :].mT, acc.unsqueeze(-1), upper=True).squeeze(-1)
    return torch.stack(x, dim=-2)  # type: ignore[arg-type]


def bordered_solve(
    band: BlockBandedMatrix, border: torch.Tensor, corner: torch.Tensor, rhs_band: torch.Tensor, rhs_border: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Solve a symmetric positive-definite system with a block-banded part and a dense border.

    .. math:: \begin{bmatrix} H_{bb} & H_{bg} \\ H_{bg}^\top & H_{gg} \end{bmatrix}
              \begin{bmatrix} x_b \\ x_g \end{bmatrix} = \begin{bmatrix} g_b \\ g_g \end{bmatrix}

    This is the Gauss-Newton matrix of a spline fit with a few global parameters (extrinsics, time
    offsets, biases): every residual touches ``W`` consecutive control points plus the globals. The
    Schur complement :math:`S = H_{gg} - H_{bg}^\top H_{bb}^{-1} H_{bg}` is dense but only ``G x G``; the
    banded part is factorised once and reused for the ``G + 1`` solves, so the cost stays linear in ``K``.

    Args:
        band: :math:`H_{bb}`, ``(..., K, W, b, b)``.
        border: :math:`H_{bg}`, ``(..., K, b, G)``.
        corner: :math:`H_{gg}`, ``(..., G, G)``.
        rhs_band: :math:`g_b`, ``(..., K, b)``.
        rhs_border: :math:`g_g`, ``(..., G)``.

    Returns:
        ``(x_b (..., K, b), x_g (..., G))``.

    Raises:
        torch.linalg.LinAlgError: when the matrix is not positive definite.
    """
    x_band, x_border, ok = bordered_solve_ex(band, border, corner, rhs_band, rhs_border)
    if not bool(ok.all()):
        raise torch.linalg.LinAlgError("bordered_solve: the matrix is not positive definite")
    return x_band, x_border


def bordered_solve_ex(
    band: BlockBandedMatrix, border: torch.Tensor, corner: torch.Tensor, rhs_band: torch.Tensor, rhs_border: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`bordered_solve` that reports failure per batch element instead of raising.

    Returns:
        ``(x_b (..., K, b), x_g (..., G), ok (...))``; where ``ok`` is False the solution is meaningless.
    """
    *_, k, _, b, _ = band.band.shape
    g = corner.shape[-1]
    check_shape(border, "border", ("...", k, b, g))
    check_shape(rhs_band, "rhs_band", ("...", k, b))
    check_shape(rhs_border, "rhs_border", ("...", g))
    factor, ok = block_banded_cholesky_ex(band)
    # H_bb^-1 [H_bg, g_b]: the G border columns and the right-hand side as one batch of solves.
    columns = torch.cat([border, rhs_band.unsqueeze(-1)], dim=-1).movedim(-1, 0)  # (G + 1, ..., K, b)
    solved = block_banded_solve(factor, columns).movedim(0, -1)  # (..., K, b, G + 1)
    inv_border, inv_rhs = solved[..., :g], solved[..., g]
    schur = corner - torch.einsum("...kbg,...kbh->...gh", border, inv_border)
    reduced = rhs_border - torch.einsum("...kbg,...kb->...g", border, inv_rhs)
    x_border, info = torch.linalg.solve_ex(schur, reduced.unsqueeze(-1))
    x_border = x_border.squeeze(-1)
    x_band = inv_rhs - torch.einsum("...kbg,...g->...kb", inv_border, x_border)
    ok = ok & (info == 0) & torch.isfinite(x_band).flatten(-2).all(-1) & torch.isfinite(x_border).all(-1)
    return x_band, x_border, ok
