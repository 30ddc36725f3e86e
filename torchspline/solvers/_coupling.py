r"""The landmark solver's coupling :math:`H_{l x}` between landmarks and the other unknowns, stored by rows.

A landmark's observations read the control poses of the segments at their reference and own times,
and the globals. A short track touches a few knots, so as a dense ``(L, N)`` matrix the coupling is
mostly zeros, and its Schur complement :math:`H_{xl} H_{ll}^{-1} H_{lx}` by a dense product costs
``2 L N²``: on a simulated 3-minute recording at 0.1 s knots (24,426 tracks, ``N = 10,820``) that was
2.1 GB of coupling and 5.7 TFLOP per step (docs/benchmarks.md, "Target-free fusion").

Here each landmark's row is kept dense from its first nonzero column to its last among the first
``n_local`` columns (the control poses'; a skyline), and dense over the rest (the globals'), ``(L, G)``.
The Schur complement is then taken over groups of landmarks whose rows start close together and have
similar widths: each group's rows are laid out over the group's columns and their Gram matrix is one
matrix product, added into the reduced matrix by slices.
"""

from __future__ import annotations

import torch

__all__ = ["LandmarkCoupling", "first_of_each"]

# The Schur update's groups: landmarks that start within this many columns (8 knots of 6), or within
# their width where that is more, and whose widths are within a factor 2.
_GROUP_COLUMNS = 48


def first_of_each(key: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(which, first)`` for int64 keys ``(n,)``: each key's index among the distinct keys (sorted),
    ``(n,)``, and each distinct key's first position in ``key``, ``(D,)``."""
    distinct, which = torch.unique(key, return_inverse=True)
    first = torch.full(distinct.shape, len(key), dtype=torch.int64, device=key.device)
    return which, first.scatter_reduce_(0, which, torch.arange(len(key), device=key.device), "amin")


class LandmarkCoupling:
    """``H_lx`` ``(L, N)`` by rows: columns below ``n_local`` as a skyline, the rest dense.

    Rows are added chunk by chunk with :meth:`add` (entries at repeated columns add up), then
    :meth:`finalise` lays them out; the products and the Schur update read the laid-out rows.

    Args:
        landmarks: ``L``.
        n: ``N``, the columns.
        n_local: the columns stored as a skyline (the rest, ``G = N - n_local``, dense per row).
    """

    def __init__(self, landmarks: int, n: int, n_local: int, dtype: torch.dtype, device: torch.device) -> None:
        self.landmarks, self.n, self.n_local = landmarks, n, n_local
        self.dtype, self.device = dtype, device
        self.global_part = torch.zeros(landmarks, n - n_local, dtype=dtype, device=device)
        self._pending: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
        self._first = torch.full((landmarks,), torch.iinfo(torch.int64).max, dtype=torch.int64, device=device)
        self._last = torch.full((landmarks,), -1, dtype=torch.int64, device=device)
        self.first = self.width = self.offset = self.values = self.entry_row = self.entry_column = None

    def add(self, landmark: torch.Tensor, columns: torch.Tensor, values: torch.Tensor, key: torch.Tensor) -> None:
        """Rows' couplings ``values`` ``(n, C)`` of ``landmark`` ``(n,)`` at ``columns`` ``(n, C)``;
        ``key`` ``(n,)`` int64 ≥ 0 is equal for rows with equal columns (rows of one landmark and one key
        are summed here, before they are stored)."""
        which, representative = first_of_each(landmark * (int(key.max()) + 1 if key.numel() else 1) + key)
        landmark, columns = landmark[representative], columns[representative]
        values = values.new_zeros(len(representative), values.shape[-1]).index_add_(0, which, values)
        is_local = columns < self.n_local
        if not bool(is_local.all()):
            outside = ~is_local
            rows = landmark.unsqueeze(-1).expand_as(columns)
            self.global_part.index_put_((rows[outside], columns[outside] - self.n_local), values[outside], accumulate=True)
            values = torch.where(is_local, values, 0.0)
        # The extents: each row's first and last local column with a nonzero entry.
        nonzero = values != 0
        big = torch.iinfo(torch.int64).max
        self._first.scatter_reduce_(0, landmark, torch.where(nonzero, columns, big).amin(-1), "amin")
        self._last.scatter_reduce_(0, landmark, torch.where(nonzero, columns, -1).amax(-1), "amax")
        self._pending.append((landmark, columns.to(torch.int32), values))

    def finalise(self) -> None:
        """Lay out the rows added, their extents from their first nonzero local entry to their last."""
        self.width = (self._last - self._first + 1).clamp(min=0)
        self.first = torch.where(self.width > 0, self._first, torch.zeros_like(self._first))
        self.offset = torch.cumsum(self.width, 0) - self.width
        total = int(self.width.sum())
        self.values = torch.zeros(total, dtype=self.dtype, device=self.device)
        for landmark, columns, values in self._pending if total else []:
            # Zeros outside a row's extent (and at the globals' columns, zeroed above) are added at its
            # ends, clamped there (to the last entry where a row has none: clamp's max wins over its min).
            low = self.offset[landmark].unsqueeze(-1)
            high = (low + self.width[landmark].unsqueeze(-1) - 1).clamp(min=0)
            position = (low - self.first[landmark].unsqueeze(-1) + columns).clamp(low, high)
            self.values.index_add_(0, position.flatten(), values.flatten())
        self._pending = []
        self.entry_row = torch.repeat_interleave(torch.arange(self.landmarks, device=self.device), self.width, output_size=total)
        self.entry_column = self.first[self.entry_row] + torch.arange(total, device=self.device) - self.offset[self.entry_row]

    def column_range(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Each row's first and last nonzero local column, int64 ``(L,)`` each; ``(n_local, -1)`` for a
        row with none."""
        seen = self.width > 0
        first = torch.where(seen, self.first, torch.full_like(self.first, self.n_local))
        return first, torch.where(seen, self.first + self.width - 1, torch.full_like(self.first, -1))

    def matvec(self, x: torch.Tensor) -> torch.Tensor:
        """``H_lx x`` ``(L,)`` for ``x`` ``(N,)``."""
        out = self.global_part @ x[self.n_local :]
        return out.index_add_(0, self.entry_row, self.values * x[self.entry_column])

    def rmatvec(self, y: torch.Tensor) -> torch.Tensor:
        """``H_lxᵀ y`` ``(N,)`` for ``y`` ``(L,)``."""
        out = torch.zeros(self.n, dtype=self.dtype, device=self.device)
        out.index_add_(0, self.entry_column, self.values * y[self.entry_row])
        out[self.n_local :] = self.global_part.mT @ y
        return out

    def rows(self, which: torch.Tensor) -> torch.Tensor:
        """The rows ``which`` (int64 ``(R,)``, distinct) dense, ``(R, N)``."""
        slot = torch.full((self.landmarks,), -1, dtype=torch.int64, device=self.device)
        slot[which] = torch.arange(len(which), device=self.device)
        out = torch.zeros(len(which), self.n, dtype=self.dtype, device=self.device)
        entries = slot[self.entry_row] >= 0
        out.view(-1).index_put_((slot[self.entry_row[entries]] * self.n + self.entry_column[entries],), self.values[entries])
        out[:, self.n_local :] = self.global_part[which]
        return out

    def to_dense(self) -> torch.Tensor:
        """``H_lx`` ``(L, N)``."""
        return self.rows(torch.arange(self.landmarks, device=self.device))

    def subtract_gram(self, h: torch.Tensor, weights: torch.Tensor, which: torch.Tensor) -> None:
        """``h -= Σ_l w_l H_lx[l]ᵀ H_lx[l]`` in place over the rows ``which`` (int64 ``(R,)``) with
        ``weights`` ``(R,)``; ``h`` ``(N, N)``, the groups' Gram matrices (:meth:`grams`) added by slices."""
        n_local = self.n_local
        for c0, c1, gram in self.grams(weights, which):
            local = c1 - c0
            h[c0:c1, c0:c1] -= gram[:local, :local]
            if self.n > n_local:
                h[c0:c1, n_local:] -= gram[:local, local:]
                h[n_local:, c0:c1] -= gram[local:, :local]
                h[n_local:, n_local:] -= gram[local:, local:]

    def grams(self, weights: torch.Tensor, which: torch.Tensor, align: int = 1):
        """``(c0, c1, gram)`` for groups of the rows ``which`` (int64 ``(R,)``) with ``weights``
        ``(R,)``: ``gram`` ``(c1 - c0 + G, c1 - c0 + G)`` is ``Σ_l w_l H_lx[l]ᵀ H_lx[l]`` over the
        group's rows at the columns ``c0 .. c1 - 1`` and then the globals'; ``c0`` and ``c1`` are
        multiples of ``align`` (or ``c1`` is ``n_local``).

        The rows are grouped by their width (powers of two) and by where they start (within
        ``_GROUP_COLUMNS`` columns or their width); each group's rows are laid out over its columns and
        the globals' and give its Gram matrix by one product."""
        if which.numel() == 0:
            return
        first, width = self.first[which], self.width[which]
        # Width classes: 0 for rows with no local column, then 1 + floor(log2(width)).
        size_class = torch.where(width > 0, torch.floor(torch.log2(width.clamp(min=1).to(torch.float64))).to(torch.int64) + 1, 0)
        classes = int(size_class.max()) + 1
        # Rows about w wide are grouped by where they start to within max(_GROUP_COLUMNS, w) columns.
        bin_size = torch.clamp(2 ** (size_class - 1).clamp(min=0), min=_GROUP_COLUMNS)
        group = (first // bin_size) * classes + size_class
        group, order = torch.sort(group, stable=True)
        members_of = torch.split(order, torch.unique_consecutive(group, return_counts=True)[1].tolist())
        g = self.n - self.n_local
        for members in members_of:
            rows, w = which[members], weights[members]
            start, span = self.first[rows], self.width[rows]
            c0 = int(start.min()) // align * align
            c1 = min(-(-max(int((start + span).max()), c0) // align) * align, self.n_local)
            layout = torch.zeros(len(rows), c1 - c0 + g, dtype=self.dtype, device=self.device)
            total = int(span.sum())
            if total:
                member = torch.repeat_interleave(torch.arange(len(rows), device=self.device), span, output_size=total)
                position = torch.arange(total, device=self.device) - (torch.cumsum(span, 0) - span)[member]
                source = self.offset[rows][member] + position
                layout.view(-1)[member * layout.shape[-1] + start[member] - c0 + position] = self.values[source]
            layout[:, c1 - c0 :] = self.global_part[rows]
            yield c0, c1, (layout * w.unsqueeze(-1)).mT @ layout
