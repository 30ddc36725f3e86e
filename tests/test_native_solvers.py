"""The solvers' C loops (torchspline._native.banded_solve and normal_equations) against the torch code
they stand in for: the grouped block-banded Cholesky solve and the binned Gauss-Newton sums."""

from __future__ import annotations

import shutil

import pytest
import torch
from helpers import motion_poses

from torchspline import SE3Spline, _native
from torchspline.lie import exp_se3
from torchspline.solvers import BlockBandedMatrix, block_banded_cholesky_ex, bordered_solve_ex
from torchspline.solvers.banded import SegmentBins, across_sequences, block_banded_solve_columns, solve_positive_definite

F64 = torch.float64
pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")


def _band(batch: tuple[int, ...], knots: int, width: int, block: int, seed: int = 0) -> BlockBandedMatrix:
    gen = torch.Generator().manual_seed(seed)
    matrix = BlockBandedMatrix.zeros(batch, knots, width, block, dtype=F64)
    if knots >= width:
        rows = torch.randn(*batch, 3 * knots, 2 * block, width * block, generator=gen, dtype=F64)
        start = torch.randint(0, knots - width + 1, (*batch, 3 * knots), generator=gen)
        matrix.add_local(start, rows.mT @ rows)
    matrix.add_diagonal(0.5)
    return matrix


@pytest.fixture
def threads():
    before = torch.get_num_threads()
    yield lambda n: torch.set_num_threads(n)
    torch.set_num_threads(before)


@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
@pytest.mark.parametrize(("knots", "width", "block"), [(1, 4, 6), (5, 4, 6), (23, 4, 6), (9, 2, 6), (11, 3, 3)])
@pytest.mark.parametrize("columns", [1, 7])
def test_native_banded_solve_equals_the_dense_and_grouped_solves(batch, knots, width, block, columns, threads):
    matrix = _band(batch, knots, width, block)
    rhs = torch.randn(*batch, knots, block, columns, generator=torch.Generator().manual_seed(1), dtype=F64)
    dense = torch.linalg.solve(matrix.to_dense(), rhs.flatten(-3, -2)).unflatten(-2, (knots, block))
    factor, ok = block_banded_cholesky_ex(matrix)
    grouped = block_banded_solve_columns(factor, rhs)
    for n in (1, 2):
        threads(n)
        x, native_ok = _native.banded_solve(matrix.band, rhs)
        assert native_ok.shape == batch and bool(native_ok.all()) and bool(ok.all())
        assert (x - dense).abs().max() <= 1e-10 * dense.abs().max()
        assert (x - grouped).abs().max() <= 1e-12 * grouped.abs().max()


def test_native_banded_solve_flags_the_indefinite_element_only():
    matrix = _band((3,), 12, 4, 6)
    matrix.band[1, 7, 0, 2, 2] = -1e6  # one element no longer positive definite
    rhs = torch.randn(3, 12, 6, 2, dtype=F64)
    x, ok = _native.banded_solve(matrix.band, rhs)
    assert ok.tolist() == [True, False, True]
    assert bool(x[1].isnan().all()) and bool(x[[0, 2]].isfinite().all())
    dense = torch.linalg.solve(matrix.to_dense()[[0, 2]], rhs[[0, 2]].flatten(-3, -2)).unflatten(-2, (12, 6))
    assert (x[[0, 2]] - dense).abs().max() <= 1e-10 * dense.abs().max()


def test_native_banded_solve_takes_square_blocks_only():
    # Blocks of 6 x 5 were read as 6 x 6: 36 elements of a 30-element band.
    band = torch.zeros(1, 1, 1, 6, 5, dtype=F64)
    with pytest.raises(ValueError, match=r"expected a band of shape \(\.\.\., K, W, b, b\), got \(1, 1, 1, 6, 5\)"):
        _native.banded_solve(band, torch.ones(1, 1, 6, 1, dtype=F64))


def test_bordered_solve_agrees_with_and_without_the_native_solve(monkeypatch):
    gen = torch.Generator().manual_seed(2)
    matrix = _band((4,), 30, 4, 6)
    border = 0.1 * torch.randn(4, 30, 6, 5, generator=gen, dtype=F64)
    corner = torch.eye(5, dtype=F64).expand(4, 5, 5) * 50.0
    rhs_b, rhs_g = torch.randn(4, 30, 6, generator=gen, dtype=F64), torch.randn(4, 5, generator=gen, dtype=F64)
    native = bordered_solve_ex(matrix, border, corner, rhs_b, rhs_g)
    monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
    torch_only = bordered_solve_ex(matrix, border, corner, rhs_b, rhs_g)
    assert torch.equal(native[2], torch_only[2]) and bool(native[2].all())
    for got, expected in zip(native[:2], torch_only[:2]):
        assert (got - expected).abs().max() <= 1e-12 * expected.abs().max()


def _binned_sums(segment, jac, residual, jac_g, knots):
    """The sums as the solvers form them in torch (SegmentBins for the band, einsums for the globals),
    or with SegmentBins.accumulate's C path unless TORCHSPLINE_NATIVE=0."""
    batch, rows, d, width = jac.shape
    g = jac_g.shape[-1]
    band = BlockBandedMatrix.zeros((batch,), knots, width // 6, 6, dtype=F64)
    gradient, border = torch.zeros(batch * knots * 6, dtype=F64), torch.zeros(batch * knots * 6, g, dtype=F64)
    bins = SegmentBins(across_sequences(segment, (batch,), knots), batch * knots)
    global_rows = jac_g.reshape(batch * rows, d, g) if g else None
    bins.accumulate(band, gradient, jac.reshape(-1, d, width), residual.reshape(-1, d), border, global_rows)
    corner = torch.einsum("bmdg,bmdh->bgh", jac_g, jac_g)
    global_gradient = torch.einsum("bmdg,bmd->bg", jac_g, residual)
    return band.band, gradient.reshape(batch, -1), border.reshape(batch, knots * 6, g), corner, global_gradient


@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("order", [2, 4])
@pytest.mark.parametrize("globals_", [0, 5])
@pytest.mark.parametrize("sorted_rows", [True, False])
@pytest.mark.parametrize("d", [2, 6, 70])  # 70: more residuals per row than the C loop's 64 scratch rows
def test_native_normal_equations_equal_the_binned_sums(batch, order, globals_, sorted_rows, d, threads, monkeypatch):
    gen = torch.Generator().manual_seed(3)
    knots, rows = 17, 200
    segment = torch.randint(0, knots - order + 1, (batch, rows), generator=gen)
    if sorted_rows:
        segment = segment.sort(-1).values
    segment[:, :20] = 0  # runs at both ends of the band
    segment[:, -20:] = knots - order
    jac = torch.randn(batch, rows, d, 6 * order, generator=gen, dtype=F64)
    jac[:, 5:9] = 0.0  # rows masked out, as padding is
    residual = torch.randn(batch, rows, d, generator=gen, dtype=F64)
    jac_g = torch.randn(batch, rows, d, globals_, generator=gen, dtype=F64)
    monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
    expected = _binned_sums(segment, jac, residual, jac_g, knots)
    monkeypatch.delenv("TORCHSPLINE_NATIVE")
    # SegmentBins.accumulate's own C path (the batch's bands as one) gives the same band, gradient, border.
    for got, want in zip(_binned_sums(segment, jac, residual, jac_g, knots)[:3], expected[:3]):
        assert got.shape == want.shape
        if want.numel():
            assert (got - want).abs().max() <= 1e-12 * want.abs().max()
    # One thread; two threads over batch elements (batch 3) or over one element's rows (batch 1).
    for n in (1, 2):
        threads(n)
        outputs = [torch.ones_like(x) for x in expected]  # added to: start from ones
        assert _native.normal_equations(segment, jac, residual, jac_g, *outputs)
        for got, want in zip(outputs, expected):
            assert got.shape == want.shape
            if want.numel():
                assert (got - 1.0 - want).abs().max() <= 1e-12 * want.abs().max().clamp_min(1.0)


def test_native_normal_equations_check_segments_and_fall_back_for_float32():
    jac, residual, jac_g = torch.randn(1, 4, 6, 24, dtype=F64), torch.randn(1, 4, 6, dtype=F64), torch.randn(1, 4, 6, 2, dtype=F64)
    outputs = [torch.zeros(1, 5, 4, 6, 6, dtype=F64), torch.zeros(1, 30, dtype=F64), torch.zeros(1, 30, 2, dtype=F64)]
    outputs += [torch.zeros(1, 2, 2, dtype=F64), torch.zeros(1, 2, dtype=F64)]
    with pytest.raises(ValueError, match=r"segments must lie in \[0, 1\]"):
        _native.normal_equations(torch.tensor([[0, 1, 2, 0]]), jac, residual, jac_g, *outputs)
    assert all(not bool(x.any()) for x in outputs)  # checked before anything was added
    first = torch.zeros(1, 4, dtype=torch.int64)
    strided = [outputs[0], outputs[1], outputs[2].mT.contiguous().mT, *outputs[3:]]
    with pytest.raises(ValueError, match="expected border contiguous"):
        _native.normal_equations(first, jac, residual, jac_g, *strided)
    assert not _native.normal_equations(first, jac.float(), residual.float(), jac_g.float(), *(x.float() for x in outputs))


@pytest.mark.parametrize("native", [True, False])
def test_solve_positive_definite_solves_or_raises(native, monkeypatch):
    if not native:
        monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
    matrix = _band((2,), 10, 4, 6)
    rhs = torch.randn(2, 10, 6, dtype=F64)
    dense = torch.linalg.solve(matrix.to_dense(), rhs.flatten(-2)).unflatten(-1, (10, 6))
    assert (solve_positive_definite(matrix, rhs) - dense).abs().max() <= 1e-10 * dense.abs().max()
    matrix.band[1, 3, 0, 1, 1] = -1e6
    with pytest.raises(torch.linalg.LinAlgError, match="not positive definite"):
        solve_positive_definite(matrix, rhs)


@pytest.mark.parametrize("batch", [1, 3])
def test_native_normal_equations_multiply_a_chained_jacobian_out_row_by_row(batch, threads):
    # Rows sharing queries (as a global-shutter frame's corners do), a subset of the outputs.
    gen = torch.Generator().manual_seed(6)
    knots, rows, d, queries, n = 12, 90, 2, 40, 18
    outputs = torch.tensor([0, 1, 2, 6, 7, 8, 15, 16, 17])
    chain = _native.ChainedJacobian(
        torch.randn(batch, rows, d, outputs.numel(), generator=gen, dtype=F64),
        torch.randn(queries, n, 24, generator=gen, dtype=F64),
        outputs,
        torch.randint(0, queries, (batch, rows), generator=gen),
    )
    manual = torch.einsum("brdk,brkw->brdw", chain.d_outputs, chain.d_local[chain.query][:, :, outputs])
    assert torch.allclose(chain.product(), manual, rtol=0, atol=1e-12)
    segment = torch.randint(0, knots - 3, (batch, rows), generator=gen).sort(-1).values
    residual = torch.randn(batch, rows, d, generator=gen, dtype=F64)
    jac_g = torch.randn(batch, rows, d, 3, generator=gen, dtype=F64)

    def sums(jacobian):
        outputs_ = [torch.zeros(batch, knots, 4, 6, 6, dtype=F64), torch.zeros(batch, 6 * knots, dtype=F64)]
        outputs_ += [torch.zeros(batch, 6 * knots, 3, dtype=F64), torch.zeros(batch, 3, 3, dtype=F64), torch.zeros(batch, 3, dtype=F64)]
        assert _native.normal_equations(segment, jacobian, residual, jac_g, *outputs_)
        return outputs_

    for n_threads in (1, 2):
        threads(n_threads)
        for got, want in zip(sums(chain), sums(manual)):
            assert (got - want).abs().max() <= 1e-12 * want.abs().max()
    bad = chain._replace(query=chain.query.clone().fill_(queries))
    with pytest.raises(ValueError, match="queries in"):
        sums(bad)
    with pytest.raises(ValueError, match="chained outputs in"):
        sums(chain._replace(outputs=torch.cat([outputs[:-1], torch.tensor([n])])))
    with pytest.raises(ValueError, match="expected d_outputs of shape"):  # fewer outputs than d_outputs' columns
        sums(chain._replace(outputs=outputs[:3]))
    with pytest.raises(ValueError, match="expected global_jacobian of shape"):  # rows that do not match
        _native.normal_equations(segment, chain, residual[:, :-1], jac_g, *sums(manual))


@pytest.mark.parametrize("order", [2, 3, 4, 5, 8])
@pytest.mark.parametrize("derivatives", [0, 1, 2])
@pytest.mark.parametrize("motion", ["random", "still", "near_pi"])
def test_rows_of_their_own_query_give_the_stored_jacobians_sums(order, derivatives, motion, threads):
    # A row whose query no neighbouring row shares (up to 6 residuals) gets its Jacobian backwards
    # through the spline's recurrences (torchspline_spline_query_rows), not as d_outputs times the
    # query's Jacobians: the sums must be the stored Jacobians' to rounding, for every output subset,
    # including those whose adjoints stay exactly zero (angular velocity alone: a gyroscope's rows),
    # and 7 residuals (the forward product) alike.
    spline = SE3Spline.from_poses(motion_poses(12, motion, batch=(2,), seed=order), dt=0.2, t0=0.1, order=order)
    gen = torch.Generator().manual_seed(order + 10 * derivatives)
    knots, queries, n = spline.num_knots, 40, 6 * (1 + derivatives)
    begin, end = spline.time_range
    t = begin + (end - begin) * torch.rand(2, queries, generator=gen, dtype=F64).sort(-1).values
    with torch.no_grad():
        stored = spline.local_jacobians(t, derivatives)
        deferred = spline.local_jacobians(t, derivatives, defer=True)
    query = torch.arange(2 * queries).reshape(2, queries)
    segment = stored[0].reshape(2, queries)
    subsets = [torch.arange(n), torch.tensor([0, 1, 2, 4])]
    if derivatives:
        subsets += [torch.tensor([6, 7, 8]), torch.tensor([0, 2, 6, 9, 10, 11] + ([13, 15, 17] if derivatives == 2 else []))]
    for outputs in subsets:
        for d in (1, 6, 7):
            d_outputs = torch.randn(2, queries, d, outputs.numel(), generator=gen, dtype=F64)
            residual = torch.randn(2, queries, d, generator=gen, dtype=F64)
            jac_g = torch.randn(2, queries, d, 2, generator=gen, dtype=F64)

            def sums(d_local):
                out = [torch.zeros(2, knots, order, 6, 6, dtype=F64), torch.zeros(2, 6 * knots, dtype=F64)]
                out += [torch.zeros(2, 6 * knots, 2, dtype=F64), torch.zeros(2, 2, 2, dtype=F64), torch.zeros(2, 2, dtype=F64)]
                assert _native.normal_equations(segment, _native.ChainedJacobian(d_outputs, d_local, outputs, query), residual, jac_g, *out)
                return out

            want = sums(stored[3].reshape(-1, n, 6 * order))
            for n_threads in (1, 2):
                threads(n_threads)
                for got, expected in zip(sums(deferred[3]), want):
                    assert (got - expected).abs().max() <= 1e-12 * expected.abs().max(), (outputs.tolist(), d)


@pytest.mark.parametrize("batch", [(), (3,)])
@pytest.mark.parametrize("derivatives", [0, 2])
def test_deferred_local_jacobians_give_the_stored_ones_sums(batch, derivatives, threads):
    # Rows of one query in a run (a frame's corners), rows that come back to an earlier query, and a
    # subset of the outputs: the C sums that compute each query's Jacobians give the stored ones' sums
    # (to rounding: the rows of a query of their own are computed backwards, as tested above).
    gen = torch.Generator().manual_seed(7)
    knots, queries, d = 14, 60, 3
    poses = exp_se3(0.4 * torch.randn(*batch, knots, 6, generator=gen, dtype=F64))
    spline = SE3Spline(poses, dt=0.1, t0=0.0)
    t = (torch.rand(*batch, queries, generator=gen, dtype=F64) * (knots - 3) * 0.1).sort(-1).values
    linearisation = spline.relative_linearisation()
    with torch.no_grad():
        stored = spline.local_jacobians(t, derivatives, linearisation)
        deferred = spline.local_jacobians(t, derivatives, linearisation, defer=True)
    assert isinstance(deferred[3], _native.DeferredJacobians) and deferred[3].shape == stored[3].shape
    for i in (0, 1, 2, 4):  # the same segments, rotations, outputs and time derivatives, to the bit
        assert torch.equal(deferred[i], stored[i])
    assert torch.equal(deferred[3].materialise(), stored[3])
    flat = max(1, len(batch) and batch[0])
    per_query = torch.arange(queries).repeat_interleave(2)  # two rows per query
    query = torch.cat([per_query, torch.randint(0, queries, (15,), generator=gen)])  # and some out of order
    query = (query + queries * torch.arange(flat)[:, None]).reshape(flat, -1)
    rows = query.shape[-1]
    segment = stored[0].reshape(-1)[query]
    outputs = torch.tensor([0, 1, 2, 4] if derivatives == 0 else [0, 1, 2, 6, 7, 12, 15, 16, 17])
    d_outputs = torch.randn(flat, rows, d, outputs.numel(), generator=gen, dtype=F64)
    residual = torch.randn(flat, rows, d, generator=gen, dtype=F64)
    jac_g = torch.randn(flat, rows, d, 2, generator=gen, dtype=F64)

    def sums(d_local):
        out = [torch.zeros(flat, knots, 4, 6, 6, dtype=F64), torch.zeros(flat, 6 * knots, dtype=F64)]
        out += [torch.zeros(flat, 6 * knots, 2, dtype=F64), torch.zeros(flat, 2, 2, dtype=F64), torch.zeros(flat, 2, dtype=F64)]
        chain = _native.ChainedJacobian(d_outputs, d_local, outputs, query)
        assert _native.normal_equations(segment, chain, residual, jac_g, *out)
        return out, chain

    for n_threads in (1, 2):
        threads(n_threads)
        (got, chain), (want, _) = sums(deferred[3]), sums(stored[3].reshape(-1, *stored[3].shape[-2:]))
        for x, y in zip(got, want):
            assert (x - y).abs().max() <= 1e-12 * y.abs().max()
    assert torch.equal(chain.product(), _native.ChainedJacobian(d_outputs, stored[3].flatten(0, -3), outputs, query).product())
    other = SE3Spline(exp_se3(torch.zeros(*batch, knots + 1, 6, dtype=F64)), dt=0.1, t0=0.0)
    with torch.no_grad():
        wrong = other.local_jacobians(t, derivatives, defer=True)[3]
    with pytest.raises(ValueError, match="deferred Jacobians of a spline of 14 knots"):
        sums(wrong)
