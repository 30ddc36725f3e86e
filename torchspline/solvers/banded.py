r"""Symmetric positive-definite block-banded systems: assembly, Cholesky factorisation and solves.

A spline residual at a time in segment ``s`` touches only control points ``s … s + order - 1``, so the
Gauss-Newton matrix :math:`J^\top J` of a spline fit is block-banded with ``order`` blocks on and
above the diagonal. Its Cholesky factor keeps the band; factorised in groups of ``S`` blocks
(:class:`BandedCholesky`), a solve costs :math:`O(K\,S^2 b^3)` for ``K`` blocks of size ``b``
instead of the dense :math:`O((K b)^3)`. Rows are summed into the band by segment
(:class:`SegmentBins`). Leading batch dims are solved together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .. import _native
from .._validation import broadcast_shapes, check_shape

__all__ = [
    "BandedCholesky",
    "BlockBandedMatrix",
    "SegmentBins",
    "across_sequences",
    "block_banded_cholesky",
    "block_banded_cholesky_ex",
    "block_banded_solve",
    "block_banded_solve_columns",
    "bordered_solve",
    "bordered_solve_ex",
    "solve_positive_definite",
    "solve_positive_definite_ex",
]


def across_sequences(index: torch.Tensor, batch: tuple[int, ...], num_blocks: int) -> torch.Tensor:
    """Block indices ``(..., M)`` of each sequence of a batch ``batch`` (each counting its own
    ``num_blocks`` blocks from 0) as one index over all sequences in order, flattened: sequence ``i``'s
    block ``j`` is ``i * num_blocks + j``."""
    sequence = torch.arange(math.prod(batch), device=index.device).reshape(*batch, 1)
    return (index + sequence * num_blocks).flatten()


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
        self.add_local_flat(across_sequences(start, tuple(batch), k), local.flatten(0, -3))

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
        for m in range(min(w, k)):  # blocks past the last row (m >= K) are ignored, as to_dense ignores them
            upper = self.band[..., : k - m, m, :, :]  # blocks (i, i + m)
            out[..., : k - m, :] += (upper @ x[..., m:, :].unsqueeze(-1)).squeeze(-1)
            if m:
                out[..., m:, :] += (upper.mT @ x[..., : k - m, :].unsqueeze(-1)).squeeze(-1)
        return out

    def to_dense(self) -> torch.Tensor:
        """The full symmetric matrix, ``(..., K b, K b)``, one block diagonal at a time."""
        *batch, k, w, b, _ = self.band.shape
        out = torch.zeros(*batch, k * b, k * b, dtype=self.band.dtype, device=self.band.device)
        blocks = out.view(-1, k, b, k, b)
        band = self.band.reshape(-1, k, w, b, b)
        rows = torch.arange(k, device=out.device)
        for m in range(min(w, k)):
            block = band[:, : k - m, m].transpose(0, 1)  # (K - m, batch, b, b): the indexed dims first
            blocks[:, rows[: k - m], :, rows[m:], :] = block
            if m:
                blocks[:, rows[m:], :, rows[: k - m], :] = block.mT
        return out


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
        self.row_segment = segment

    def gather(self, values: torch.Tensor) -> torch.Tensor:
        """Per-row ``values`` ``(M, ...)`` in bins, ``(bins, capacity, ...)``, zero where padded."""
        return torch.cat([values, values.new_zeros(1, *values.shape[1:])])[self.table]

    def accumulate(
        self,
        band: BlockBandedMatrix,
        gradient: torch.Tensor,
        jacobian: torch.Tensor,
        residual: torch.Tensor,
        border: torch.Tensor | None = None,
        global_jacobian: torch.Tensor | None = None,
    ) -> None:
        """Add the rows' Gauss-Newton sums: ``J^T J`` to ``band``, ``J^T r`` to ``gradient`` and, with
        ``global_jacobian``, ``J^T J_g`` to ``border``, all in place.

        Args:
            band: the ``(..., K, W, b, b)`` band, its blocks counted as the segments are.
            gradient: ``(S K b,)``, the band's rows flattened (``S`` sequences).
            jacobian: ``(M, d, W b)``, each row's Jacobian with respect to the ``W`` blocks from its
                segment on.
            residual: ``(M, d)``.
            border: ``(S K b, G)``.
            global_jacobian: ``(M, d, G)``, the rows' Jacobians with respect to ``G`` other parameters.
        """
        if self._accumulated_natively(band, gradient, jacobian, residual, border, global_jacobian):
            return
        width = jacobian.shape[-1]
        jac_bins = self.gather(jacobian).flatten(1, 2)  # (bins, capacity d, W b)
        band.add_local_flat(self.segment, jac_bins.mT @ jac_bins)
        index = (self.segment.unsqueeze(-1) * band.band.shape[-1] + torch.arange(width, device=jacobian.device)).flatten()
        gradient.index_add_(0, index, (jac_bins.mT @ self.gather(residual).flatten(1).unsqueeze(-1)).flatten())
        if global_jacobian is not None and border is not None:
            g_bins = self.gather(global_jacobian).flatten(1, 2)
            border.index_add_(0, index, (jac_bins.mT @ g_bins).reshape(-1, global_jacobian.shape[-1]))

    def _accumulated_natively(self, band, gradient, jacobian, residual, border, global_jacobian) -> bool:
        """:meth:`accumulate` by the C loop (:func:`torchspline._native.normal_equations`) where it
        applies (blocks of 6, float64 on the CPU), the sequences' bands as one band of ``S K`` blocks
        (each row reaches its own sequence's blocks only); False where it did nothing."""
        width, block = band.band.shape[-3], band.band.shape[-1]
        if block != 6 or jacobian.shape[-1] != 6 * width or not band.band.is_contiguous():
            return False
        rows, d = residual.shape
        g = 0 if global_jacobian is None or border is None else global_jacobian.shape[-1]
        flat = band.band.view(1, -1, width, 6, 6)
        global_rows = global_jacobian.unsqueeze(0) if g else jacobian.new_zeros(1, rows, d, 0)
        border_rows = border.view(1, -1, g) if g else jacobian.new_zeros(1, 6 * flat.shape[1], 0)
        unused = (jacobian.new_zeros(1, g, g), jacobian.new_zeros(1, g))  # J_g^T J_g and J_g^T r, not asked for here
        rows_of = (self.row_segment.unsqueeze(0), jacobian.unsqueeze(0), residual.unsqueeze(0), global_rows)
        return _native.normal_equations(*rows_of, flat, gradient.view(1, -1), border_rows, *unused)


def solve_positive_definite(matrix: BlockBandedMatrix, rhs: torch.Tensor) -> torch.Tensor:
    """``H^-1 rhs`` for the block-banded ``H`` of ``matrix`` (batch ``(...)``) and ``rhs`` ``(..., K, b)``:
    the C solve (:func:`torchspline._native.banded_solve`) where it applies, else
    :func:`block_banded_cholesky` and :func:`block_banded_solve`.

    Raises:
        torch.linalg.LinAlgError: when the matrix is not positive definite.
    """
    solution, ok = solve_positive_definite_ex(matrix, rhs)
    if not bool(ok.all()):
        raise torch.linalg.LinAlgError("solve_positive_definite: the matrix is not positive definite")
    return solution


def solve_positive_definite_ex(matrix: BlockBandedMatrix, rhs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`solve_positive_definite` that reports failure per batch element instead of raising:
    ``(solution (..., K, b), ok (...))``, the solution of an element that is not positive definite
    unspecified (batch elements never mix)."""
    if tuple(rhs.shape[:-2]) == tuple(matrix.band.shape[:-4]):
        found = _native.banded_solve(matrix.band, rhs.unsqueeze(-1))
        if found is not None:
            return found[0].squeeze(-1), found[1]
    factor, ok = block_banded_cholesky_ex(matrix)
    return block_banded_solve(factor, rhs), ok


@dataclass
class BandedCholesky:
    """The lower Cholesky factor of a block-banded matrix, its blocks grouped ``group`` at a time.

    With ``group >= W - 1`` a band of ``W`` blocks couples only neighbouring groups, so the matrix is
    block tridiagonal in groups and its factor is too: ``diagonal[i]`` the factor of group ``i``,
    ``below[i]`` the coupling of group ``i + 1`` to group ``i``. Groups of 8 blocks (48 x 48 for
    SE(3) control poses) make the factorisation and the solves loops over ``K / 8`` dense steps
    instead of ``K`` steps of 6 x 6 blocks, whose cost was Python's, not arithmetic: factorising and
    solving 16 right-hand sides took 254 ms block by block and 33 ms grouped for 1203 knots, 42 and
    6 ms for 203, 72 and 48 ms for a batch of 8 x 203 (2-core CI VM; groups of 4 to 12 within 20 %
    of each other). The last group is padded with identity blocks.

    Attributes:
        diagonal: ``(..., N, group b, group b)`` lower triangular.
        below: ``(..., N - 1, group b, group b)``.
        num_blocks: ``K``, the matrix's blocks before padding.
        block: ``b``.
    """

    diagonal: torch.Tensor
    below: torch.Tensor
    num_blocks: int
    block: int

    def expanded(self, batch: tuple[int, ...]) -> BandedCholesky:
        """The factor broadcast to the batch shape ``batch`` (views, no copies)."""
        if tuple(self.diagonal.shape[:-3]) == tuple(batch):
            return self
        diagonal = self.diagonal.expand(*batch, *self.diagonal.shape[-3:])
        return BandedCholesky(diagonal, self.below.expand(*batch, *self.below.shape[-3:]), self.num_blocks, self.block)


def _grouped(band: torch.Tensor, group: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The group-diagonal ``(..., N, S b, S b)`` and group-subdiagonal ``(..., N, S b, S b)`` (the
    last one unused) of the symmetric matrix whose upper band is ``band`` ``(..., K, W, b, b)``."""
    *batch, k_total, w, b, _ = band.shape
    groups = -(-k_total // group)
    device = band.device
    row = torch.arange(k_total, device=device).unsqueeze(-1).expand(k_total, w)
    col = row + torch.arange(w, device=device)
    inside = col < k_total  # entries past the last block are ignored
    row, col, offset = row[inside], col[inside], torch.arange(w, device=device).expand(k_total, w)[inside]
    values = band[..., row, offset, :, :]  # (..., P, b, b): block (row, col)
    same = row // group == col // group
    diagonal = band.new_zeros(*batch, groups, group, group, b, b)
    below = band.new_zeros(*batch, groups, group, group, b, b)
    diagonal[..., row[same] // group, row[same] % group, col[same] % group, :, :] = values[..., same, :, :]
    mirror = same & (offset > 0)
    diagonal[..., row[mirror] // group, col[mirror] % group, row[mirror] % group, :, :] = values[..., mirror, :, :].mT
    # Block (row, col) with col in the next group: the lower block (col, row) of the coupling.
    below[..., row[~same] // group, col[~same] % group, row[~same] % group, :, :] = values[..., ~same, :, :].mT
    padding = torch.arange(k_total, groups * group, device=device)
    eye = torch.eye(b, dtype=band.dtype, device=device)
    diagonal[..., padding // group, padding % group, padding % group, :, :] = eye

    def dense(x: torch.Tensor) -> torch.Tensor:
        return x.transpose(-3, -2).reshape(*batch, groups, group * b, group * b)

    return dense(diagonal), dense(below)


def block_banded_cholesky(matrix: BlockBandedMatrix) -> BandedCholesky:
    """Lower Cholesky factor of a symmetric positive-definite block-banded matrix.

    Args:
        matrix: the upper band, ``(..., K, W, b, b)``.

    Returns:
        A :class:`BandedCholesky`, for :func:`block_banded_solve`.

    Raises:
        torch.linalg.LinAlgError: when the matrix is not positive definite.
    """
    factor, ok = block_banded_cholesky_ex(matrix)
    if not bool(ok.all()):
        raise torch.linalg.LinAlgError("block_banded_cholesky: the matrix is not positive definite")
    return factor


def block_banded_cholesky_ex(matrix: BlockBandedMatrix, group: int = 8) -> tuple[BandedCholesky, torch.Tensor]:
    """:func:`block_banded_cholesky` that reports failure per batch element instead of raising.

    Batch elements never mix, so a matrix that is not positive definite spoils only its own factor.

    Args:
        matrix: the upper band, ``(..., K, W, b, b)``.
        group: blocks per dense step (raised to ``W - 1`` when smaller).

    Returns:
        ``(factor, ok (...))``: ``ok`` is False where the matrix is not positive definite (that
        element's factor is then meaningless).
    """
    band = matrix.band
    check_shape(band, "band", ("...", "K", "W", "b", "b"))
    *batch, k_total, w, b, _ = band.shape
    group = max(group, w - 1)
    diagonal, coupling = _grouped(band, group)
    ok = torch.ones(batch, dtype=torch.bool, device=band.device)
    factors, below = [], []
    for i in range(diagonal.shape[-3]):
        schur = diagonal[..., i, :, :]
        if i:
            schur = schur - below[-1] @ below[-1].mT
        factor, info = torch.linalg.cholesky_ex(schur)
        ok = ok & (info == 0)
        factors.append(factor)
        if i + 1 < diagonal.shape[-3]:
            # F_i = H[i+1, i] L_i^-T, from L_i F_i^T = H[i+1, i]^T.
            below.append(torch.linalg.solve_triangular(factor, coupling[..., i, :, :].mT, upper=False).mT)
    empty = diagonal.new_zeros(*batch, 0, group * b, group * b)
    return BandedCholesky(torch.stack(factors, -3), torch.stack(below, -3) if below else empty, k_total, b), ok


def block_banded_solve(factor: BandedCholesky, rhs: torch.Tensor) -> torch.Tensor:
    """Solve ``H x = rhs`` given the factor from :func:`block_banded_cholesky`.

    Args:
        factor: the factor of ``H``, batch shape ``(...)``.
        rhs: ``(..., K, b)`` (leading dims broadcasting against the factor's).

    Returns:
        ``x``, shape ``(..., K, b)``.
    """
    k_total, b = factor.num_blocks, factor.block
    check_shape(rhs, "rhs", ("...", k_total, b))
    batch = tuple(factor.diagonal.shape[:-3])
    full = broadcast_shapes(tuple(rhs.shape[:-2]), batch)
    batch = full[len(full) - len(batch) :]
    # The right-hand sides beyond the factor's batch as columns of one solve.
    columns = rhs.expand(*full, k_total, b).reshape(-1, *batch, k_total, b).movedim(0, -1)
    return block_banded_solve_columns(factor.expanded(batch), columns).movedim(-1, 0).reshape(*full, k_total, b)


def block_banded_solve_columns(factor: BandedCholesky, rhs: torch.Tensor) -> torch.Tensor:
    """:func:`block_banded_solve` for ``C`` right-hand sides as columns, ``rhs`` ``(..., K, b, C)`` with
    the factor's batch shape ``(...)``; returns ``x`` ``(..., K, b, C)``.

    Columns rather than leading dims: each step is then one batched ``(S b) x (S b)`` by ``(S b) x C``
    product, where a leading dim of right-hand sides broadcast the factor, which matmul copies per
    right-hand side (``bordered_solve_ex`` of a batch of 8 x 203 knots with 16 columns: 39 ms
    broadcast, docs/benchmarks.md has the columns' figure).
    """
    k_total, b = factor.num_blocks, factor.block
    batch = tuple(factor.diagonal.shape[:-3])
    check_shape(rhs, "rhs", (*batch, k_total, b, "C"))
    groups, size = factor.diagonal.shape[-3], factor.diagonal.shape[-1]
    c = rhs.shape[-1]
    padded = torch.cat([rhs, rhs.new_zeros(*batch, groups * size // b - k_total, b, c)], -3).reshape(*batch, groups, size, c)
    y: list[torch.Tensor] = []
    for i in range(groups):
        acc = padded[..., i, :, :]
        if i:
            acc = acc - factor.below[..., i - 1, :, :] @ y[-1]
        y.append(torch.linalg.solve_triangular(factor.diagonal[..., i, :, :], acc, upper=False))
    x: list[torch.Tensor] = [y[-1]] * groups
    for i in range(groups - 1, -1, -1):
        acc = y[i]
        if i + 1 < groups:
            acc = acc - factor.below[..., i, :, :].mT @ x[i + 1]
        x[i] = torch.linalg.solve_triangular(factor.diagonal[..., i, :, :].mT, acc, upper=True)
    return torch.stack(x, -3).reshape(*batch, groups * size // b, b, c)[..., :k_total, :, :]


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
    # H_bb^-1 [H_bg, g_b]: the G border columns and the right-hand side as the columns of one solve.
    solved, ok = _banded_columns(band, torch.cat([border, rhs_band.unsqueeze(-1)], dim=-1))
    inv_border, inv_rhs = solved[..., :g], solved[..., g]
    schur = corner - torch.einsum("...kbg,...kbh->...gh", border, inv_border)
    reduced = rhs_border - torch.einsum("...kbg,...kb->...g", border, inv_rhs)
    # By Cholesky, which fails where the Schur complement (so the whole matrix) is not positive definite;
    # an LU solve had called an indefinite corner ok.
    factor, factored = cholesky_or_identity(schur)
    x_border = torch.cholesky_solve(reduced.unsqueeze(-1), factor).squeeze(-1)
    x_band = inv_rhs - torch.einsum("...kbg,...g->...kb", inv_border, x_border)
    ok = ok & factored & torch.isfinite(x_band).flatten(-2).all(-1) & torch.isfinite(x_border).all(-1)
    return x_band, x_border, ok


def cholesky_or_identity(matrix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The lower Cholesky factors of symmetric matrices ``(..., n, n)``, the identity in place of each that
    is not positive definite (so that a batch's solves and inverses go on), and which were, ``(...)``."""
    factor, info = torch.linalg.cholesky_ex(matrix)
    ok = info == 0
    eye = torch.eye(matrix.shape[-1], dtype=matrix.dtype, device=matrix.device)
    return torch.where(ok[..., None, None], factor, eye), ok


def schur_complement_ex(band: BlockBandedMatrix, border: torch.Tensor, corner: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    r"""The Schur complement :math:`S = H_{gg} - H_{bg}^\top H_{bb}^{-1} H_{bg}` of :func:`bordered_solve`'s
    system: the Gauss-Newton matrix of the globals with the band eliminated, whose inverse is the
    globals' block of the whole matrix's inverse (their marginal covariance, for whitened residuals).

    Args:
        band: :math:`H_{bb}`, ``(..., K, W, b, b)``.
        border: :math:`H_{bg}`, ``(..., K, b, G)``.
        corner: :math:`H_{gg}`, ``(..., G, G)``.

    Returns:
        ``(S (..., G, G), ok (...))``; where ``ok`` is False (the band not positive definite) ``S`` is meaningless.
    """
    *_, k, _, b, _ = band.band.shape
    check_shape(border, "border", ("...", k, b, corner.shape[-1]))
    if corner.shape[-1] == 0:  # no globals: nothing to eliminate into (the C loop takes no empty columns)
        ok = block_banded_cholesky_ex(band)[1]
        return corner.expand(*broadcast_shapes(tuple(corner.shape[:-2]), tuple(ok.shape)), 0, 0), ok
    solved, ok = _banded_columns(band, border)
    schur = corner - torch.einsum("...kbg,...kbh->...gh", border, solved)
    return schur, ok & torch.isfinite(schur).flatten(-2).all(-1)


def _banded_columns(band: BlockBandedMatrix, columns: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``H_bb^-1 columns`` for ``columns`` ``(..., K, b, C)`` (batch dims broadcast with the band's) by the
    C loop where it applies, else by :func:`block_banded_cholesky_ex`; and ``ok`` per batch element."""
    batch = broadcast_shapes(tuple(columns.shape[:-3]), tuple(band.band.shape[:-4]))
    columns = columns.expand(*batch, *columns.shape[-3:])
    found = _native.banded_solve(band.band.expand(*batch, *band.band.shape[-4:]), columns)
    if found is not None:
        return found
    factor, ok = block_banded_cholesky_ex(band)
    return block_banded_solve_columns(factor.expanded(batch), columns), ok
