"""The landmark solver's coupling by rows (torchspline.solvers._coupling) against the same matrix dense."""

from __future__ import annotations

import pytest
import torch

from torchspline.solvers import _coupling
from torchspline.solvers._coupling import LandmarkCoupling

F64 = torch.float64


def _rows(seed: int, landmarks: int, n: int, n_local: int):
    """Chunks of rows ``(landmark, columns, values, key)`` with the fusion problem's shapes and some
    awkward ones: narrow rows (a track a few knots long), wide ones (reaching across the recording),
    a repeated column, rows with exact zeros at their ends (a masked row, a basis weight of 0), a
    landmark with globals only and landmarks never seen."""
    generator = torch.Generator().manual_seed(seed)
    chunks = []
    for _ in range(3):
        rows = 60
        landmark = torch.randint(0, landmarks - 2, (rows,), generator=generator)  # the last two unseen
        start = torch.randint(0, n_local - 24, (rows,), generator=generator)
        wide = landmark % 5 == 0
        start = torch.where(wide, torch.randint(0, 6, (rows,), generator=generator), start)
        reach = torch.where(wide, n_local - 24, 0) * torch.rand(rows, generator=generator)
        columns = torch.cat(
            [
                start.unsqueeze(-1) + torch.arange(12),
                (start + reach.long()).clamp(max=n_local - 12).unsqueeze(-1) + torch.arange(12),
                torch.arange(n_local, n).expand(rows, -1),
            ],
            -1,
        )
        columns[:, 1] = columns[:, 0]  # a repeated column adds up
        values = torch.randn(rows, columns.shape[-1], generator=generator, dtype=F64)
        values[:, :2] = 0.0  # zeros at a row's start: outside the skyline's extent
        values[landmark == landmarks - 3, : columns.shape[-1] - (n - n_local)] = 0.0  # globals only
        values[rows // 2] = 0.0  # a masked row
        key = torch.unique(columns, dim=0, return_inverse=True)[1]
        chunks.append((landmark, columns, values, key))
    return chunks


def _both(seed: int = 0, landmarks: int = 40, n: int = 300, n_local: int = 294):
    coupling = LandmarkCoupling(landmarks, n, n_local, F64, torch.device("cpu"))
    dense = torch.zeros(landmarks, n, dtype=F64)
    for landmark, columns, values, key in _rows(seed, landmarks, n, n_local):
        coupling.add(landmark, columns, values, key)
        dense.view(-1).index_add_(0, (landmark.unsqueeze(-1) * n + columns).flatten(), values.flatten())
    coupling.finalise()
    return coupling, dense


def test_rows_products_and_ranges_are_the_dense_matrixs():
    coupling, dense = _both()
    torch.testing.assert_close(coupling.to_dense(), dense, rtol=0, atol=1e-13)
    generator = torch.Generator().manual_seed(1)
    x, y = torch.randn(dense.shape[1], generator=generator, dtype=F64), torch.randn(dense.shape[0], generator=generator, dtype=F64)
    torch.testing.assert_close(coupling.matvec(x), dense @ x, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(coupling.rmatvec(y), dense.T @ y, rtol=1e-12, atol=1e-12)
    which = torch.tensor([7, 0, 38, 3])
    torch.testing.assert_close(coupling.rows(which), dense[which], rtol=0, atol=1e-13)
    local = dense[:, : coupling.n_local] != 0
    columns = torch.arange(coupling.n_local)
    first, last = coupling.column_range()
    assert first.tolist() == torch.where(local, columns, coupling.n_local).amin(-1).tolist()
    assert last.tolist() == torch.where(local, columns, -1).amax(-1).tolist()
    assert first[-1] == coupling.n_local and last[-1] == -1  # unseen
    assert int(coupling.width[-3]) == 0 and bool(coupling.global_part[-3].ne(0).any())  # globals only
    # The skyline holds the rows from their first nonzero to their last, not the dense matrix.
    assert coupling.values.numel() == int((last - first + 1).clamp(min=0).sum()) < dense[:, : coupling.n_local].numel()


@pytest.mark.parametrize("group_columns", [48, 6, 100000])
def test_the_schur_update_of_a_subset_is_the_dense_products(group_columns, monkeypatch):
    # Groups of one knot, the default, and all rows in one group per width class.
    monkeypatch.setattr(_coupling, "_GROUP_COLUMNS", group_columns)
    coupling, dense = _both(seed=2)
    generator = torch.Generator().manual_seed(3)
    which = torch.randperm(dense.shape[0], generator=generator)[:30]
    weights = torch.rand(30, generator=generator, dtype=F64) + 0.1
    start = torch.randn(dense.shape[1], dense.shape[1], generator=generator, dtype=F64)
    found = start.clone()
    coupling.subtract_gram(found, weights, which)
    expected = start - dense[which].T @ (weights.unsqueeze(-1) * dense[which])
    torch.testing.assert_close(found, expected, rtol=1e-12, atol=1e-12)
    untouched = start.clone()
    coupling.subtract_gram(untouched, weights[:0], which[:0])
    assert torch.equal(untouched, start)


def test_no_rows_and_no_globals():
    empty = LandmarkCoupling(3, 12, 12, F64, torch.device("cpu"))
    empty.finalise()
    assert torch.equal(empty.to_dense(), torch.zeros(3, 12, dtype=F64))
    assert torch.equal(empty.matvec(torch.ones(12, dtype=F64)), torch.zeros(3, dtype=F64))
    coupling, dense = _both(seed=4, n=200, n_local=200)
    h = torch.zeros(200, 200, dtype=F64)
    coupling.subtract_gram(h, torch.ones(40, dtype=F64), torch.arange(40))
    torch.testing.assert_close(h, -dense.T @ dense, rtol=1e-12, atol=1e-12)
