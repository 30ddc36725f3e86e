"""The landmark solver's H_xx by knot blocks (torchspline.solvers._knot_blocks) against the same matrix dense."""

from __future__ import annotations

import pytest
import torch

from torchspline.solvers._knot_blocks import KnotBlockMatrix

F64 = torch.float64
B, ORDER = 6, 4


def _both(knots: int = 40, globals_: int = 5, reach: int = 8, seed: int = 0):
    """Grams of the fusion problem's rows added both ways: IMU-like rows (a segment and the globals),
    track rows (two segments, overlapping or far apart, and some of the globals), a band from the
    IMU terms' closed form."""
    generator = torch.Generator().manual_seed(seed)
    n = B * knots + globals_
    blocks = KnotBlockMatrix(knots, B, globals_, reach, F64, torch.device("cpu"))
    dense = torch.zeros(n, n, dtype=F64)
    band = torch.randn(knots, ORDER, B, B, generator=generator, dtype=F64)
    knot_global = torch.randn(B * knots, globals_, generator=generator, dtype=F64)
    corner = torch.randn(globals_, globals_, generator=generator, dtype=F64)
    corner = corner + corner.T
    band[:, 0] = band[:, 0] + band[:, 0].mT
    blocks.add_band(band, knot_global, corner)
    for i in range(knots):
        for m in range(min(ORDER, knots - i)):
            dense[B * i : B * i + B, B * (i + m) : B * (i + m) + B] += band[i, m]
            if m:
                dense[B * (i + m) : B * (i + m) + B, B * i : B * i + B] += band[i, m].T
    dense[: B * knots, B * knots :] += knot_global
    dense[B * knots :, : B * knots] += knot_global.T
    dense[B * knots :, B * knots :] += corner
    local = torch.arange(B * ORDER)
    segments = knots - ORDER + 1
    for far in (False, True):
        rows = 30
        segment_a = torch.randint(0, segments, (rows,), generator=generator)
        step = torch.randint(0, segments, (rows,), generator=generator) if far else torch.randint(0, 3, (rows,), generator=generator)
        segment_b = (segment_a + step) % segments  # overlapping, near and far, either side
        used = torch.tensor([0, 2, 3]) + B * knots
        columns = torch.cat([segment_a.unsqueeze(-1) * B + local, segment_b.unsqueeze(-1) * B + local, used.expand(rows, -1)], -1)
        jacobian = torch.randn(rows, 2, columns.shape[-1], generator=generator, dtype=F64)
        grams = jacobian.mT @ jacobian
        blocks.add_grams(columns, grams)
        dense.view(-1).index_add_(0, (columns.unsqueeze(-1) * n + columns.unsqueeze(-2)).flatten(), grams.flatten())
    return blocks, dense


def test_the_blocks_are_the_dense_matrixs():
    blocks, dense = _both()
    torch.testing.assert_close(blocks.to_dense(), dense, rtol=1e-13, atol=1e-12)
    torch.testing.assert_close(blocks.diagonal(), dense.diagonal(), rtol=1e-13, atol=1e-12)
    assert blocks.far()[0].numel() > 0  # pairs beyond the band were stored by keys
    k = blocks.num_knots
    i, j = torch.randint(0, k, (200,)), torch.randint(0, k, (200,))
    expected = dense[: B * k, : B * k].reshape(k, B, k, B)[i, :, j, :]
    torch.testing.assert_close(blocks.blocks(i, j), expected, rtol=1e-13, atol=1e-12)
    rows, columns = torch.tensor([3, 0, 17, 39]), torch.tensor([38, 1, 17])
    expected = dense[(rows.unsqueeze(-1) * B + torch.arange(B)).flatten()][:, (columns.unsqueeze(-1) * B + torch.arange(B)).flatten()]
    torch.testing.assert_close(blocks.knot_submatrix(rows, columns), expected, rtol=1e-13, atol=1e-12)
    pattern = dense[: B * k, : B * k].reshape(k, B, k, B).ne(0).any(-1).any(1)
    assert torch.equal(blocks.block_pattern(), pattern)


@pytest.mark.parametrize("reach", [1, 4, 100])
def test_any_reach_gives_the_same_matrix(reach):
    blocks, dense = _both(knots=20, reach=reach, seed=1)
    torch.testing.assert_close(blocks.to_dense(), dense, rtol=1e-13, atol=1e-12)


def test_columns_that_are_not_whole_knot_blocks_are_refused():
    blocks = KnotBlockMatrix(10, B, 2, 4, F64, torch.device("cpu"))
    columns = torch.arange(1, 1 + B).unsqueeze(0)  # a block shifted by one column
    with pytest.raises(ValueError, match="whole knot blocks"):
        blocks.add_grams(columns, torch.ones(1, B, B, dtype=F64))
