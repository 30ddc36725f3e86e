r"""The landmark solver's trajectory-and-globals matrix :math:`H_{xx}` by knot blocks instead of dense.

``N = b K + G`` columns: ``b`` per control pose (knot), then the globals'. The IMU terms couple knots
a spline order apart, a feature track's observations its reference knots with its own; the far
couplings are few (a track's reference with its observations, when the track is long). Stored:

- ``near``: the upper knot blocks ``(i, i + m)`` for ``m < reach``, ``(K, reach, b, b)``;
- the farther upper blocks ``(i, j)``, ``j - i >= reach``, as sorted keys ``i K + j`` and their blocks;
- ``knot_global`` ``(b K, G)`` and ``corner`` ``(G, G)``.

Dense, the matrix was ``(6K + G)²``: 10.4 GB for a 10-minute recording at 0.1 s knots.
"""

from __future__ import annotations

import torch

from .banded import BlockBandedMatrix

__all__ = ["KnotBlockMatrix"]


class KnotBlockMatrix:
    """A symmetric ``(N, N)`` matrix, ``N = b K + G``, by knot blocks (module docstring).

    Args:
        num_knots: ``K``.
        block: ``b``, columns per knot.
        globals_size: ``G``.
        reach: knot blocks closer than this are stored in the band ``near``.
    """

    def __init__(self, num_knots: int, block: int, globals_size: int, reach: int, dtype: torch.dtype, device: torch.device) -> None:
        self.num_knots, self.block, self.globals_size = num_knots, block, globals_size
        self.reach = max(1, min(reach, num_knots))
        self.near = torch.zeros(num_knots, self.reach, block, block, dtype=dtype, device=device)
        self.knot_global = torch.zeros(num_knots * block, globals_size, dtype=dtype, device=device)
        self.corner = torch.zeros(globals_size, globals_size, dtype=dtype, device=device)
        self._far_keys = torch.zeros(0, dtype=torch.int64, device=device)
        self._far_blocks = torch.zeros(0, block, block, dtype=dtype, device=device)
        self._pending: list[tuple[torch.Tensor, torch.Tensor]] = []

    @property
    def device(self) -> torch.device:
        return self.near.device

    @property
    def shape(self) -> tuple[int, int]:
        n = self.num_knots * self.block + self.globals_size
        return n, n

    def add_band(self, band: torch.Tensor, knot_global: torch.Tensor, corner: torch.Tensor) -> None:
        """Add a block band ``(K, w, b, b)`` (block ``(i, i + m)`` at ``[i, m]``; those past the last
        knot ignored), the knot-global part ``(b K, G)`` and the corner ``(G, G)``."""
        k, width = self.num_knots, band.shape[1]
        self.near[:, : min(width, self.reach)] += band[:, : self.reach]
        for m in range(self.reach, min(width, k)):
            rows = torch.arange(k - m, device=band.device)
            self._pending.append((rows * k + rows + m, band[: k - m, m]))
        self.knot_global += knot_global
        self.corner += corner

    def add_grams(self, columns: torch.Tensor, grams: torch.Tensor) -> None:
        """Add ``grams`` ``(n, C, C)`` at ``columns`` ``(n, C)``: each row's columns are whole knot
        blocks (``b k .. b k + b - 1``, in increasing order within a block) and then globals'
        columns (at least ``b K``); repeated knots add up."""
        b, k = self.block, self.num_knots
        n, c = columns.shape
        local = int((columns[0] < b * k).sum()) if n else 0
        nk = local // b
        knots = columns[:, :local].reshape(n, nk, b)[..., 0] // b  # (n, nk)
        if bool((columns[:, :local].reshape(n, nk, b) != knots.unsqueeze(-1) * b + torch.arange(b, device=columns.device)).any()):
            raise ValueError(f"add_grams expects whole knot blocks of {b} columns first, got columns {columns[0].tolist()}")
        blocks = grams[:, :local, :local].reshape(n, nk, b, nk, b).transpose(2, 3)  # (n, nk, nk, b, b)
        ki, kj = knots.unsqueeze(-1).expand(n, nk, nk), knots.unsqueeze(-2).expand(n, nk, nk)
        # The upper blocks only (i <= j); a diagonal block takes every pair of its knot's columns.
        upper = ki <= kj
        ki, kj, blocks = ki[upper], kj[upper], blocks[upper]
        distance = kj - ki
        near = distance < self.reach
        self.near.view(-1, b, b).index_add_(0, ki[near] * self.reach + distance[near], blocks[near])
        if not bool(near.all()):
            self._pending.append((ki[~near] * k + kj[~near], blocks[~near]))
        if c > local:
            rows = (knots.unsqueeze(-1) * b + torch.arange(b, device=columns.device)).reshape(n, local)
            global_columns = columns[:, local:] - b * k
            g = c - local
            self.knot_global.index_put_(
                (rows.unsqueeze(-1).expand(n, local, g), global_columns.unsqueeze(-2).expand(n, local, g)),
                grams[:, :local, local:],
                accumulate=True,
            )
            self.corner.index_put_(
                (global_columns.unsqueeze(-1).expand(n, g, g), global_columns.unsqueeze(-2).expand(n, g, g)),
                grams[:, local:, local:],
                accumulate=True,
            )

    def far(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The blocks beyond the band: sorted distinct keys ``i K + j`` (``i < j``), int64 ``(F,)``, and
        their blocks ``(F, b, b)``; the blocks added since the last call are summed in here, once."""
        if self._pending:
            new_keys, new_blocks = zip(*self._pending)
            keys, blocks = torch.cat([self._far_keys, *new_keys]), torch.cat([self._far_blocks, *new_blocks])
            self._pending = []
            self._far_keys, which = torch.unique(keys, return_inverse=True)
            self._far_blocks = blocks.new_zeros(len(self._far_keys), *blocks.shape[1:]).index_add_(0, which, blocks)
        return self._far_keys, self._far_blocks

    def diagonal(self) -> torch.Tensor:
        """``(N,)``."""
        return torch.cat([self.near[:, 0].diagonal(dim1=-2, dim2=-1).flatten(), self.corner.diagonal()])

    def blocks(self, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        """The knot blocks ``H[b i .. b i + b - 1, b j .. b j + b - 1]``, ``(n, b, b)``, for knots
        ``i`` and ``j`` (int64 ``(n,)`` each, any order)."""
        low, high = torch.minimum(i, j), torch.maximum(i, j)
        distance = high - low
        near = distance < self.reach
        out = self.near[low, distance.clamp(max=self.reach - 1)] * near[:, None, None]
        far_keys, far_blocks = self.far()
        if far_keys.numel():
            key = low * self.num_knots + high
            slot = torch.searchsorted(far_keys, key).clamp(max=len(far_keys) - 1)
            found = ~near & (far_keys[slot] == key)
            out = torch.where(found[:, None, None], far_blocks[slot], out)
        return torch.where((i > j)[:, None, None], out.mT, out)

    def knot_submatrix(self, rows: torch.Tensor, columns: torch.Tensor) -> torch.Tensor:
        """The knots ``rows`` (int64 ``(r,)``) by knots ``columns`` (``(c,)``), ``(b r, b c)``."""
        r, c, b = len(rows), len(columns), self.block
        grid = self.blocks(rows.repeat_interleave(c), columns.repeat(r))
        return grid.reshape(r, c, b, b).transpose(1, 2).reshape(r * b, c * b)

    def block_pattern(self) -> torch.Tensor:
        """Which knot blocks hold a nonzero, bool ``(K, K)`` (symmetric)."""
        k, device = self.num_knots, self.near.device
        pattern = torch.zeros(k, k, dtype=torch.bool, device=device)
        i, m = self.near.ne(0).flatten(-2).any(-1).nonzero().unbind(-1)
        inside = i + m < k  # a band's blocks past the last knot are not the matrix's
        pattern[i[inside], (i + m)[inside]] = True
        far_keys, far_blocks = self.far()
        keys = far_keys[far_blocks.ne(0).flatten(-2).any(-1)]
        pattern[keys // k, keys % k] = True
        return pattern | pattern.mT

    def to_dense(self) -> torch.Tensor:
        """``(N, N)``."""
        k, b, n = self.num_knots, self.block, self.shape[0]
        out = torch.zeros(n, n, dtype=self.near.dtype, device=self.near.device)
        out[: k * b, : k * b] = BlockBandedMatrix(self.near).to_dense()  # the same layout as near
        blocks = out[: k * b, : k * b].view(k, b, k, b)
        far_keys, far_blocks = self.far()
        i, j = far_keys // k, far_keys % k
        blocks[i, :, j, :] = far_blocks
        blocks[j, :, i, :] = far_blocks.mT
        out[: k * b, k * b :] = self.knot_global
        out[k * b :, : k * b] = self.knot_global.mT
        out[k * b :, k * b :] = self.corner
        return out
