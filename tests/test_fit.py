"""Tests of least-squares spline fitting (torchspline.fit) and the block-banded solver."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import pose_error, random_walk_poses

from torchspline import SE3Spline, SplitSpline
from torchspline import fit as fit_module
from torchspline.errors import ShapeError, TorchsplineError
from torchspline.fit import fit_pose_spline, fit_rd_spline
from torchspline.lie import exp_se3, exp_so3, log_so3
from torchspline.solvers import BlockBandedMatrix, block_banded_cholesky, block_banded_cholesky_ex, block_banded_solve, bordered_solve
from torchspline.solvers.banded import SegmentBins

F64 = torch.float64


def sample_times(spline, per_segment: int) -> torch.Tensor:
    start, end = spline.time_range
    return torch.linspace(start, end, spline.num_segments * per_segment + 1, dtype=F64)


@pytest.mark.parametrize("cls", [SE3Spline, SplitSpline])
@pytest.mark.parametrize("order", [4, 5])
def test_fit_recovers_the_spline_that_made_the_samples(cls, order):
    truth = cls.from_poses(random_walk_poses(12, step=0.4, seed=order), dt=0.1, t0=0.7, order=order)
    t = sample_times(truth, 15)
    with torch.no_grad():
        samples = truth.evaluate(t, derivatives=0).pose
    spline, report = fit_pose_spline(t, samples, dt=0.1, spline_type=cls, order=order)
    assert spline.num_knots == truth.num_knots and spline.t0 == truth.t0
    assert bool(report.converged.all())
    assert pose_error(spline.reference_poses, truth.reference_poses) < 1e-7
    assert report.rms_rotation < 1e-9 and report.rms_translation < 1e-9
    assert torch.all(report.cost[1:] <= report.cost[:-1]), "accepted steps never raise the cost"


@pytest.mark.parametrize("cls", [SE3Spline, SplitSpline])
def test_fit_over_many_turns(cls):
    # Ten full turns: every control pose sits far (in absolute angle) from the identity.
    k, dt = 64, 0.1
    yaw = torch.arange(k, dtype=F64) * (20 * math.pi / (k - 1))
    control = torch.eye(4, dtype=F64).repeat(k, 1, 1)
    control[:, :3, :3] = exp_so3(torch.stack([0.2 * yaw.sin(), torch.zeros(k, dtype=F64), yaw], -1))
    control[:, :3, 3] = torch.stack([yaw.cos(), yaw.sin(), 0.05 * yaw], -1)
    truth = cls.from_poses(control, dt=dt)
    t = sample_times(truth, 8)
    with torch.no_grad():
        samples = truth.evaluate(t, derivatives=0).pose
    spline, report = fit_pose_spline(t, samples, dt=dt, spline_type=cls)
    # Exact samples: the cost falls to float rounding (about 1e-29) in four steps; the step test
    # stops it there, where steps still round the cost down by 1e-5 to 1e-2 of itself and the
    # relative-decrease test alone ran all 30 iterations (SplitSpline, 2026-12-20, AMD EPYC).
    assert bool(report.converged.all())
    assert len(report.cost) <= 8
    assert pose_error(spline.evaluate(t, derivatives=0).pose, samples) < 1e-8


def test_fit_to_noisy_samples_leaves_the_noise():
    truth = SE3Spline.from_poses(random_walk_poses(20, step=0.2, seed=3), dt=0.2)
    t = sample_times(truth, 40)
    gen = torch.Generator().manual_seed(4)
    with torch.no_grad():
        clean = truth.evaluate(t, derivatives=0).pose
    sigma_p, sigma_r = 0.01, 0.005
    noise = torch.cat(
        [sigma_p * torch.randn(len(t), 3, generator=gen, dtype=F64), sigma_r * torch.randn(len(t), 3, generator=gen, dtype=F64)], -1
    )
    noisy = clean.clone()
    noisy[:, :3, :3] = exp_so3(noise[:, 3:]) @ clean[:, :3, :3]
    noisy[:, :3, 3] += noise[:, :3]
    spline, report = fit_pose_spline(t, noisy, dt=0.2, rotation_weight=1 / sigma_r, translation_weight=1 / sigma_p)
    # The residual is the noise (3 dof each), less what the 6K parameters absorb.
    assert 0.85 * sigma_p * math.sqrt(3) < report.rms_translation < 1.05 * sigma_p * math.sqrt(3)
    assert 0.85 * sigma_r * math.sqrt(3) < report.rms_rotation < 1.05 * sigma_r * math.sqrt(3)
    # And the fit is far closer to the truth than the samples are.
    assert pose_error(spline.evaluate(t, derivatives=0).pose, clean) < 0.5 * noise.abs().max()


def test_batched_fit_equals_looped():
    truths = [SE3Spline.from_poses(random_walk_poses(9, seed=s), dt=0.1) for s in (5, 6)]
    t = sample_times(truths[0], 10)
    with torch.no_grad():
        samples = torch.stack([s.evaluate(t, derivatives=0).pose for s in truths])
    samples[1] = exp_se3(torch.full((6,), 0.01, dtype=F64)) @ samples[1]
    batched, report = fit_pose_spline(t, samples, dt=0.1)
    assert report.converged.shape == (2,)
    for b in range(2):
        single, _ = fit_pose_spline(t, samples[b], dt=0.1)
        assert pose_error(batched.reference_poses[b], single.reference_poses) < 1e-8


@pytest.mark.parametrize("cls", [SE3Spline, SplitSpline])
def test_batched_fit_with_own_times_and_padding_equals_each_alone(cls):
    # Two recordings on their own times, the second shorter: padded, its padding masked (and garbage).
    truths = [cls.from_poses(random_walk_poses(14, seed=s), dt=0.1) for s in (7, 8)]
    gen = torch.Generator().manual_seed(9)
    t_a = torch.sort(torch.rand(120, generator=gen, dtype=F64) * 1.1)[0]
    t_b = torch.sort(torch.rand(70, generator=gen, dtype=F64) * 0.8)[0] + 0.05
    with torch.no_grad():
        samples = [truths[0].evaluate(t_a, 0).pose, truths[1].evaluate(t_b, 0).pose]
    samples[1] = exp_se3(torch.full((6,), 0.02, dtype=F64)) @ samples[1]  # not on a spline
    t = torch.stack([t_a, torch.cat([t_b, torch.full((50,), math.nan, dtype=F64)])])
    poses = torch.stack([samples[0], torch.cat([samples[1], torch.full((50, 4, 4), math.nan, dtype=F64)])])
    mask = torch.arange(120) < torch.tensor([[120], [70]])
    batched, report = fit_pose_spline(t, poses, 0.1, mask=mask, spline_type=cls, t0=0.0)
    assert batched.batch_shape == (2,) and report.converged.all()
    for b, (times, own) in enumerate(zip((t_a, t_b), samples)):
        single, single_report = fit_pose_spline(times, own, 0.1, spline_type=cls, t0=0.0)
        k = single.num_knots
        assert k <= batched.num_knots
        assert pose_error(batched.reference_poses[b, :k], single.reference_poses) < 1e-10
        assert abs(float(report.rms_translation[b] - single_report.rms_translation)) < 1e-12
        # The same minimum. (Not the same iteration count: batched and alone differ in the last bits
        # from the first step on, and near a cost of 1e-30 when each stops is rounding.)
        assert abs(float(report.cost[-1, b] - single_report.cost[-1])) <= 1e-12 * float(single_report.cost[0])
    with pytest.raises(ShapeError, match="at least one sample of every batch element"):
        fit_pose_spline(t, poses, 0.1, mask=torch.stack([mask[0], torch.zeros(120, dtype=torch.bool)]))
    with pytest.raises(ShapeError, match="mask must be a bool tensor"):
        fit_pose_spline(t, poses, 0.1, mask=mask.to(F64))
    with pytest.raises(ShapeError, match=r"mask must have shape \(M,\) or \(\.\.\., M\)"):
        fit_pose_spline(t, poses, 0.1, mask=mask[:, :60])


@pytest.mark.parametrize("cls", [SE3Spline, SplitSpline])
def test_fit_in_chunks_of_samples_equals_one_chunk(monkeypatch, cls):
    # The batch of test_batched_fit_with_own_times_and_padding... in chunks of 16 samples per sequence
    # (8 chunks, the last one short) against all 120 at once: the same sums, so the same fit.
    truths = [cls.from_poses(random_walk_poses(14, seed=s), dt=0.1) for s in (7, 8)]
    gen = torch.Generator().manual_seed(9)
    t = torch.sort(torch.rand(2, 120, generator=gen, dtype=F64) * 1.1)[0]
    with torch.no_grad():
        poses = torch.stack([truth.evaluate(t[b], 0).pose for b, truth in enumerate(truths)])
    poses = exp_se3(0.01 * torch.randn(2, 120, 6, generator=gen, dtype=F64)) @ poses  # noisy: not on a spline
    calls = []
    name = "_pose_rows_closed_form" if cls is SE3Spline else "_pose_rows_reverse_mode"
    rows = getattr(fit_module, name)
    monkeypatch.setattr(fit_module, name, lambda spline, t, *rest: calls.append(t.shape) or rows(spline, t, *rest))
    whole, whole_report = fit_pose_spline(t, poses, 0.1, spline_type=cls, t0=0.0)
    assert {shape[-1] for shape in calls} == {120}
    monkeypatch.setattr(fit_module, "_CHUNK_ROWS", 32)
    monkeypatch.setattr(fit_module, "_MIN_CHUNK_SAMPLES", 16)
    calls.clear()
    chunked, chunked_report = fit_pose_spline(t, poses, 0.1, spline_type=cls, t0=0.0)
    assert [shape[-1] for shape in calls[:8]] == [16] * 7 + [8]
    assert pose_error(chunked.reference_poses, whole.reference_poses) < 1e-12
    assert torch.allclose(chunked_report.cost, whole_report.cost, rtol=1e-12, atol=0.0)


@pytest.mark.grad
@pytest.mark.parametrize("batch", [(), (2,)])
def test_pose_rows_in_closed_form_equal_reverse_mode(batch):
    # fit_pose_spline's SE(3) residual Jacobians against reverse mode through evaluate_local, at
    # rotation errors from 0 to about 2.8 rad.
    spline = SE3Spline.from_poses(random_walk_poses(9, step=0.5, seed=4, batch=batch), dt=0.1)
    gen = torch.Generator().manual_seed(5)
    t = spline.t0 + torch.rand(*batch, 40, generator=gen, dtype=F64) * (spline.time_range[1] - spline.t0)
    with torch.no_grad():
        pose = spline.evaluate(t, 0).pose
    offsets = torch.randn(*batch, 40, 6, generator=gen, dtype=F64) * torch.linspace(0.0, 1.6, 40, dtype=F64).unsqueeze(-1)
    measured = exp_se3(offsets) @ pose
    linearisation = spline.relative_linearisation()
    arguments = (spline, t, measured[..., :3, :3], measured[..., :3, 3], linearisation)
    closed_r, closed_jac = fit_module._pose_rows_closed_form(*arguments)
    reverse_r, reverse_jac = fit_module._pose_rows_reverse_mode(*arguments)
    assert (closed_r - reverse_r).abs().max() < 1e-12
    assert (closed_jac - reverse_jac).abs().max() < 1e-10


def test_fit_rejects_bad_input():
    t = torch.linspace(0, 1, 10, dtype=F64)
    with pytest.raises(ShapeError, match=r"t must have shape \(M,\) or \(\.\.\., M\) with M = 9"):
        fit_pose_spline(t, torch.eye(4, dtype=F64).repeat(9, 1, 1), dt=0.1)
    with pytest.raises(ShapeError, match=r"t must have shape \(M,\) or \(\.\.\., M\) with M = 10 .*, got list"):
        fit_pose_spline(t.tolist(), torch.eye(4, dtype=F64).repeat(10, 1, 1), dt=0.1)
    with pytest.raises(ValueError, match="float64 seconds or int64 nanoseconds"):
        fit_pose_spline(t.float(), torch.eye(4, dtype=F64).repeat(10, 1, 1), dt=0.1)
    # dt = 0 had raised ZeroDivisionError, a NaN dt math.ceil's ValueError, and no samples torch's RuntimeError.
    for dt in (0, -0.1, math.nan):
        with pytest.raises(ShapeError, match="dt must be a positive number of seconds"):
            fit_pose_spline(t, torch.eye(4, dtype=F64).repeat(10, 1, 1), dt=dt)
        with pytest.raises(ShapeError, match="dt must be a positive number of seconds"):
            fit_rd_spline(t, torch.zeros(10, 2, dtype=F64), dt=dt)
    with pytest.raises(ShapeError, match=r"t must have shape \(M,\) and M >= 1, got \(0,\)"):
        fit_rd_spline(t[:0], torch.zeros(0, 2, dtype=F64), dt=0.1)


def test_a_batch_element_whose_steps_are_rejected_fits_as_it_would_alone():
    # A fast, noisy element needs damped retries: the batch had stopped retrying at the first element's
    # success, holding it back an iteration each time (capped at 3 iterations: 10.35 in the batch, 10.23
    # alone; uncapped, 22 iterations instead of 19).
    t = torch.linspace(0, 1, 60, dtype=F64)
    easy = exp_se3(torch.stack([t, t.sin(), 0 * t, 0 * t, 0 * t, 0.5 * t], -1))
    noise = 0.3 * torch.randn(60, 6, generator=torch.Generator().manual_seed(0), dtype=F64)
    hard = exp_se3(torch.stack([t, 0 * t, 0 * t, 9 * t, 4 * t.sin(), 7 * t], -1) + noise)
    for iterations in (3, 30):
        both, report = fit_pose_spline(t, torch.stack([easy, hard]), 0.1, max_iterations=iterations)
        for b, poses in enumerate((easy, hard)):
            alone, alone_report = fit_pose_spline(t, poses, 0.1, max_iterations=iterations)
            assert torch.allclose(both.reference_poses[b], alone.reference_poses, rtol=0, atol=1e-10)
            assert bool(report.converged[b]) == bool(alone_report.converged)
            torch.testing.assert_close(report.cost[-1, b], alone_report.cost[-1], rtol=1e-9, atol=1e-18)


def test_a_pose_that_is_not_finite_is_refused_naming_it():
    # One NaN pose had ended the fit unconverged at a NaN RMS, or, the first sample (which seeds a
    # knot), in a LinAlgError for the whole batch; one the mask leaves out is ignored.
    t = torch.linspace(0, 1, 30, dtype=F64)
    poses = exp_se3(torch.stack([t, t.sin(), 0 * t, 0 * t, 0 * t, 0.5 * t], -1)).expand(2, -1, -1, -1).clone()
    poses[1, 17, 0, 3] = math.nan
    with pytest.raises(TorchsplineError, match=r"finite poses .* got 1 that are not \(the first: batch element \(1,\), sample 17\)"):
        fit_pose_spline(t, poses, 0.1)
    with pytest.raises(TorchsplineError, match=r"the first: sample 0\)"):
        fit_pose_spline(t, torch.where(t[:, None, None] == 0, math.nan, poses[0]), 0.1)
    mask = torch.ones(2, 30, dtype=torch.bool)
    mask[1, 17] = False
    _, report = fit_pose_spline(t, poses, 0.1, mask=mask)
    assert bool(report.converged.all()) and bool(torch.isfinite(report.rms_translation).all())


@pytest.mark.parametrize("order", [2, 4, 6])
def test_rd_fit_reproduces_polynomials_of_its_degree(order):
    t = torch.linspace(-1, 2, 60, dtype=F64)
    values = torch.stack([t ** (order - 1), 3 - 2 * t, t.square()], -1).unsqueeze(0).repeat(2, 1, 1)
    values[1] *= -1
    spline = fit_rd_spline(t, values, dt=0.4, order=order)
    got = spline.evaluate(t).value
    exact = values if order >= 3 else values[..., :2]
    assert torch.allclose(got[..., : exact.shape[-1]], exact, atol=1e-7)


def test_a_float32_rd_fit_with_undetermined_control_points_factorises():
    # Samples only at the knots of a cubic spline leave two directions undetermined: with the ridge of
    # 1e-12, below float32's rounding, 6 of these 18 float32 fits failed their factorisation (LinAlgError).
    for stop, count, dt in [(1, 11, 0.1), (2, 21, 0.1), (1, 21, 0.05), (3, 31, 0.1), (1, 6, 0.2), (1, 101, 0.01)]:
        t = torch.linspace(0, stop, count, dtype=F64)
        noise = torch.randn(count, 3, generator=torch.Generator().manual_seed(count), dtype=F64)
        for values in (torch.stack([t**3, t.sin()], -1), torch.stack([t.cos(), t], -1), noise):
            for dtype in (F64, torch.float32):
                spline = fit_rd_spline(t, values.to(dtype), dt=dt)
                assert spline.num_knots == count + 2 and spline.control_points.dtype == dtype
                assert (spline.evaluate(t).value.double() - values).abs().max() < (1e-10 if dtype == F64 else 1e-5)


# (blocks, band width, blocks per dense step): one group, several with a partial last one, a group
# smaller than the band (raised to W - 1), a band narrower than the group.
@pytest.mark.parametrize(("k", "w", "group"), [(11, 4, 8), (5, 4, 8), (37, 4, 8), (21, 6, 2), (10, 2, 3)])
def test_block_banded_solver_matches_dense(k, w, group):
    gen = torch.Generator().manual_seed(7)
    b = 3
    matrix = BlockBandedMatrix.zeros((2,), k, w, b, dtype=F64)
    start = torch.randint(0, k - w + 1, (2, 4 * k), generator=gen)
    jac = torch.randn(2, 4 * k, 5, w * b, generator=gen, dtype=F64)
    matrix.add_local(start, jac.mT @ jac)
    matrix.add_diagonal(1e-3)
    dense = matrix.to_dense()
    assert torch.allclose(dense, dense.mT)
    rhs = torch.randn(2, k, b, generator=gen, dtype=F64)
    factor, ok = block_banded_cholesky_ex(matrix, group=group)
    assert bool(ok.all())
    x = block_banded_solve(factor, rhs)
    assert torch.allclose(x.flatten(-2), torch.linalg.solve(dense, rhs.flatten(-2)), atol=1e-9)
    assert torch.allclose(matrix.matvec(x), rhs, atol=1e-9)
    # Several right-hand sides in front of the batch (as bordered_solve passes its border columns).
    many = torch.randn(3, 2, k, b, generator=gen, dtype=F64)
    expected = torch.linalg.solve(dense, many.flatten(-2).unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(block_banded_solve(factor, many).flatten(-2), expected, atol=1e-9)
    assert torch.allclose(block_banded_solve(block_banded_cholesky(matrix), rhs), x, atol=1e-12)


def test_block_banded_cholesky_flags_the_indefinite_element_of_a_batch():
    gen = torch.Generator().manual_seed(3)
    k, w, b = 19, 4, 2
    matrix = BlockBandedMatrix.zeros((2,), k, w, b, dtype=F64)
    jac = torch.randn(2, 80, 3, w * b, generator=gen, dtype=F64)
    matrix.add_local(torch.randint(0, k - w + 1, (2, 80), generator=gen), jac.mT @ jac)
    matrix.add_diagonal(1e-2)
    matrix.band[1, 12, 0] -= 1e3 * torch.eye(b, dtype=F64)  # the second element's block 12 (group 1)
    factor, ok = block_banded_cholesky_ex(matrix)
    assert ok.tolist() == [True, False]
    rhs = torch.randn(2, k, b, generator=gen, dtype=F64)
    expected = torch.linalg.solve(matrix.to_dense()[0], rhs[0].flatten())
    assert torch.allclose(block_banded_solve(factor, rhs)[0].flatten(), expected, atol=1e-9)


def _dense_normal_equations(start, jac, r, k, b):
    """``J^T J`` and ``J^T r`` of per-row blocks placed at block column ``start``, built densely."""
    *batch, rows, d, width = jac.shape
    full = torch.zeros(*batch, rows, d, k * b, dtype=F64)
    for idx in torch.cartesian_prod(*[torch.arange(n) for n in batch]).reshape(-1, len(batch)) if batch else [()]:
        idx = tuple(int(i) for i in idx)
        for i in range(rows):
            s = int(start[idx + (i,)]) * b
            full[idx + (i,)][:, s : s + width] = jac[idx + (i,)]
    full = full.flatten(-3, -2)
    return full.mT @ full, (full.mT @ r.flatten(-2).unsqueeze(-1)).squeeze(-1)


@pytest.mark.parametrize("batch", [(), (2,)])
def test_segment_bins_sum_rows_like_the_dense_normal_equations(batch):
    gen = torch.Generator().manual_seed(9)
    k, w, b, d, rows = 9, 4, 3, 2, 50
    # Uneven on purpose: most rows in one segment, some segments empty, rows unsorted.
    start = torch.where(torch.rand(*batch, rows, generator=gen) < 0.6, 2, torch.randint(0, k - w + 1, (*batch, rows), generator=gen))
    start[..., :3] = k - w
    jac = torch.randn(*batch, rows, d, w * b, generator=gen, dtype=F64)
    r = torch.randn(*batch, rows, d, generator=gen, dtype=F64)
    expected_h, expected_g = _dense_normal_equations(start, jac, r, k, b)

    flat_batch = math.prod(batch)
    bins = SegmentBins((start + torch.arange(flat_batch).reshape(*batch, 1) * k).flatten(), flat_batch * k)
    used = bins.table[bins.table < flat_batch * rows]
    assert torch.equal(used.sort().values, torch.arange(flat_batch * rows))  # every row once
    assert bins.table.numel() <= 2 * flat_batch * rows + flat_batch * k
    assert bool((bins.segment.diff() >= 0).all())
    jac_bins = bins.gather(jac.reshape(-1, d, w * b)).flatten(1, 2)
    band = BlockBandedMatrix.zeros(batch, k, w, b, dtype=F64)
    band.add_local_flat(bins.segment, jac_bins.mT @ jac_bins)
    gradient = torch.zeros(flat_batch * k * b, dtype=F64)
    index = (bins.segment.unsqueeze(-1) * b + torch.arange(w * b)).flatten()
    gradient.index_add_(0, index, (jac_bins.mT @ bins.gather(r.reshape(-1, d)).flatten(1).unsqueeze(-1)).flatten())
    assert torch.allclose(band.to_dense(), expected_h, atol=1e-12)
    assert torch.allclose(gradient.reshape(*batch, k * b), expected_g, atol=1e-12)

    per_row = BlockBandedMatrix.zeros(batch, k, w, b, dtype=F64)
    per_row.add_local(start, jac.mT @ jac)
    assert torch.allclose(per_row.to_dense(), expected_h, atol=1e-12)


def test_block_banded_cholesky_rejects_indefinite():
    matrix = BlockBandedMatrix.zeros((), 3, 2, 2, dtype=F64)
    matrix.add_diagonal(-1.0)
    with pytest.raises(torch.linalg.LinAlgError):
        block_banded_cholesky(matrix)


@pytest.mark.parametrize("batch", [(), (2,)])
def test_bordered_solve_matches_dense(batch):
    gen = torch.Generator().manual_seed(8)
    k, w, b, g = 9, 4, 6, 5
    band = BlockBandedMatrix.zeros(batch, k, w, b, dtype=F64)
    start = torch.randint(0, k - w + 1, (*batch, 60), generator=gen)
    jac_band = torch.randn(*batch, 60, 3, w * b, generator=gen, dtype=F64)
    jac_global = torch.randn(*batch, 60, 3, g, generator=gen, dtype=F64)
    band.add_local(start, jac_band.mT @ jac_band)
    band.add_diagonal(1e-6)
    # The border couples each residual's W blocks with the globals.
    border = torch.zeros(*batch, k * b, g, dtype=F64)
    local = jac_band.mT @ jac_global  # (..., 60, W b, G)
    for idx in torch.cartesian_prod(*[torch.arange(n) for n in batch]).reshape(-1, len(batch)) if batch else [()]:
        idx = tuple(int(i) for i in idx)
        for i in range(60):
            s = int(start[idx + (i,)]) * b
            border[idx][s : s + w * b] += local[idx + (i,)]
    corner = (jac_global.mT @ jac_global).sum(-3) + 1e-6 * torch.eye(g, dtype=F64)
    rhs_b = torch.randn(*batch, k, b, generator=gen, dtype=F64)
    rhs_g = torch.randn(*batch, g, generator=gen, dtype=F64)
    x_b, x_g = bordered_solve(band, border.unflatten(-2, (k, b)), corner, rhs_b, rhs_g)
    dense = torch.cat([torch.cat([band.to_dense(), border], -1), torch.cat([border.mT, corner], -1)], -2)
    expected = torch.linalg.solve(dense, torch.cat([rhs_b.flatten(-2), rhs_g], -1))
    assert torch.allclose(torch.cat([x_b.flatten(-2), x_g], -1), expected, atol=1e-8)


def test_bordered_solve_refuses_an_indefinite_corner_per_element():
    # A positive definite band and an indefinite corner: the whole matrix is indefinite. The Schur
    # complement's LU solve had called it ok; its Cholesky does not. Element 0 is definite.
    from torchspline.solvers import bordered_solve_ex

    k, w, b = 4, 2, 2
    band = BlockBandedMatrix.zeros((2,), k, w, b, dtype=F64)
    band.add_diagonal(2.0)
    border = torch.zeros(2, k, b, 2, dtype=F64)
    corner = torch.stack([torch.eye(2, dtype=F64), torch.diag(torch.tensor([1.0, -1.0], dtype=F64))])
    _, x_g, ok = bordered_solve_ex(band, border, corner, torch.ones(2, k, b, dtype=F64), torch.ones(2, 2, dtype=F64))
    assert ok.tolist() == [True, False] and torch.allclose(x_g[0], torch.ones(2, dtype=F64))
    with pytest.raises(torch.linalg.LinAlgError):
        bordered_solve(band, border, corner, torch.ones(2, k, b, dtype=F64), torch.ones(2, 2, dtype=F64))


@pytest.mark.parametrize(("k", "w"), [(2, 4), (2, 6), (1, 4), (3, 4)])
def test_block_banded_matvec_ignores_blocks_past_the_last_row(k, w):
    # Bands wider than the matrix (W >= K + 2) made matvec's slices negative: a RuntimeError.
    gen = torch.Generator().manual_seed(1)
    matrix = BlockBandedMatrix(torch.randn(k, w, 2, 2, generator=gen, dtype=F64))
    x = torch.randn(k, 2, generator=gen, dtype=F64)
    assert torch.allclose(matrix.matvec(x).flatten(), matrix.to_dense() @ x.flatten(), atol=1e-12)


def test_knots_in_a_gap_of_the_samples_start_on_the_geodesic_between_its_ends():
    # A body turning at 1 rad/s about z, sampled at 100 Hz but for a 1 s dropout: the knots no sample
    # pins down had started at the nearest sample's pose, a step mid-gap that the fit kept as a spike
    # of angular velocity (measured 15.1 rad/s), now 1.00 rad/s; the samples' fit is unchanged.
    t = torch.arange(0.0, 3.0, 0.01, dtype=torch.float64)
    t = t[(t < 1.0) | (t > 2.0)]
    poses = exp_se3(torch.stack([t, 0 * t, 0 * t, 0 * t, 0 * t, t], -1))
    spline, report = fit_pose_spline(t, poses, dt=0.05)
    gap = torch.linspace(1.0, 2.0, 101, dtype=torch.float64)
    speed = spline.evaluate(gap, derivatives=1).angular_velocity_body.norm(dim=-1)
    assert float(speed.max()) < 1.1 and float(report.rms_rotation) < 1e-6, float(speed.max())


def test_fit_cost_weighs_positions_by_translation_weight_and_rotations_by_rotation_weight():
    # The reported cost is sum(w_t^2 |p_m - p|^2 + w_r^2 |log(R^T R_m)|^2) at the fitted spline, by hand.
    truth = SE3Spline.from_poses(random_walk_poses(12, step=0.2, seed=3), dt=0.2)
    t = sample_times(truth, 30)
    gen = torch.Generator().manual_seed(9)
    with torch.no_grad():
        noisy = exp_se3(0.02 * torch.randn(len(t), 6, generator=gen, dtype=F64)) @ truth.evaluate(t, derivatives=0).pose
    w_t, w_r = 100.0, 7.0
    spline, report = fit_pose_spline(t, noisy, dt=0.2, rotation_weight=w_r, translation_weight=w_t)
    with torch.no_grad():
        fitted = spline.evaluate(t, derivatives=0).pose
    position = (noisy[:, :3, 3] - fitted[:, :3, 3]).square().sum()
    rotation = log_so3(fitted[:, :3, :3].mT @ noisy[:, :3, :3]).square().sum()
    assert float(report.cost[-1]) == pytest.approx(float(w_t**2 * position + w_r**2 * rotation), rel=1e-9)
    assert float(report.rms_translation) == pytest.approx(math.sqrt(float(position) / len(t)), rel=1e-9)


def test_knots_in_a_gap_start_on_the_geodesic_between_its_two_samples():
    # A 1 s dropout between two poses: the knots no sample pins down start on the rotation geodesic from one
    # to the other (angle(R_l, R_k) + angle(R_k, R_r) = angle(R_l, R_r)) and on the line between the positions.
    left = exp_se3(torch.tensor([0.1, 0.2, -0.3, 0.9, -0.4, 0.3], dtype=F64))
    right = exp_se3(torch.tensor([1.0, -0.5, 0.2, -0.2, 0.8, 0.5], dtype=F64))
    t = torch.tensor([0.0, 1.0], dtype=F64)
    knots = fit_module._initial_references(t, torch.ones(2, dtype=torch.bool), torch.stack([left, right]), 0.0, 0.1, 12, 4)

    def angle(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return log_so3(a.mT @ b).norm(dim=-1)

    inside = [k for k in range(12) if 0.15 < (k + 1 - 2) * 0.1 < 0.85]
    assert len(inside) >= 5
    rotations = knots[inside, :3, :3]
    total = angle(left[:3, :3], right[:3, :3])
    assert torch.allclose(angle(left[:3, :3], rotations) + angle(rotations, right[:3, :3]), total.expand(len(inside)), atol=1e-10)
    fraction = (torch.tensor(inside, dtype=F64) - 1) * 0.1
    assert torch.allclose(angle(left[:3, :3], rotations), fraction * total, atol=1e-10)
    expected = left[:3, 3] + fraction.unsqueeze(-1) * (right[:3, 3] - left[:3, 3])
    assert torch.allclose(knots[inside, :3, 3], expected, atol=1e-12)


def test_a_single_sample_fits_at_its_pose():
    # One sample: its right neighbour is itself. The start's gap interpolation (6cfe21e) had gathered a
    # second sample that does not exist (RuntimeError: index 1 is out of bounds).
    t = torch.tensor([0.3], dtype=torch.float64)
    poses = exp_se3(torch.tensor([[0.1, -0.2, 0.05, 0.3, -0.1, 0.2]], dtype=torch.float64))
    spline, _ = fit_pose_spline(t, poses, 0.1)
    assert torch.allclose(spline.evaluate(t).pose.detach(), poses, atol=1e-9)
