"""The landmark solver's band-and-border step (torchspline.solvers._band_border) against the dense
Cholesky of the same damped system, on systems with the fusion problem's sparsity."""

from __future__ import annotations

import pytest
import torch

from torchspline.solvers import _band_border
from torchspline.solvers._knot_blocks import KnotBlockMatrix
from torchspline.solvers.landmarks import _System

F64 = torch.float64
ORDER, BLOCK = 4, 6


def _structured_system(knots: int, globals_: int, tracks: list[tuple[int, list[int]]], seed: int, knowing: bool) -> _System:
    """IMU-like rows on every segment (its 4 knots and the globals) and, for each track ``(reference
    segment, observed segments)``, one row per observation touching both segments, its landmark and the
    globals: the sparsity of fuse_tracks' system."""
    generator = torch.Generator().manual_seed(seed)
    n = BLOCK * knots + globals_
    system = _System(n, len(tracks), F64, torch.device("cpu"), knots=(knots, ORDER) if knowing else None)
    local = torch.arange(ORDER * BLOCK)
    global_columns = torch.arange(BLOCK * knots, n)
    for segment in range(knots - ORDER + 1):
        columns = torch.cat([segment * BLOCK + local, global_columns])
        jacobian = torch.randn(6, columns.numel(), generator=generator, dtype=F64)
        residual = torch.randn(6, generator=generator, dtype=F64)
        _add_gram(system, columns, jacobian.T @ jacobian)
        system.g_x[columns] += jacobian.T @ residual
    for landmark, (reference, observed) in enumerate(tracks):
        rows = len(observed)
        segment_b = torch.tensor(observed)
        segment_a = torch.full_like(segment_b, reference)
        columns = torch.cat(
            [segment_a.unsqueeze(-1) * BLOCK + local, segment_b.unsqueeze(-1) * BLOCK + local, global_columns.expand(rows, -1)], -1
        )
        jac_x = torch.randn(rows, 2, columns.shape[-1], generator=generator, dtype=F64)
        jac_l = torch.randn(rows, 2, generator=generator, dtype=F64)
        residual = torch.randn(rows, 2, generator=generator, dtype=F64)
        system.add_rows(jac_x, columns, jac_l, torch.full_like(segment_b, landmark), residual, segment_a * knots + segment_b)
    system.finish()
    return system


def _add_gram(system: _System, columns: torch.Tensor, gram: torch.Tensor) -> None:
    """``gram`` ``(C, C)`` at ``columns`` ``(C,)`` of the system's ``H_xx``, by knot blocks or dense."""
    if isinstance(system.h_xx, KnotBlockMatrix):
        system.h_xx.add_grams(columns.unsqueeze(0), gram.unsqueeze(0))
    else:
        system.h_xx[columns.unsqueeze(-1), columns] += gram


def _shift_diagonal(system: _System, column: int, value: float) -> None:
    """Add ``value`` to ``H_xx[column, column]``."""
    h = system.h_xx
    if not isinstance(h, KnotBlockMatrix):
        h[column, column] += value
    elif column < h.num_knots * BLOCK:
        h.near[column // BLOCK, 0, column % BLOCK, column % BLOCK] += value
    else:
        h.corner[column - h.num_knots * BLOCK, column - h.num_knots * BLOCK] += value


def _pair(knots: int, globals_: int, tracks, seed: int = 0) -> tuple[_System, _System]:
    return _structured_system(knots, globals_, tracks, seed, True), _structured_system(knots, globals_, tracks, seed, False)


@pytest.fixture
def always_planned(monkeypatch):
    """Plans by the flop count alone, taken when it is below the dense one's: at these sizes the
    dense Cholesky is faster, and the C band's flops are weighted as dearer."""
    monkeypatch.setattr(_band_border, "_BAND_FLOP_COST", 1.0)
    monkeypatch.setattr(_band_border, "_ADVANTAGE", 1.0)
    monkeypatch.setattr(_band_border, "_MIN_COLUMNS", 0)


def _long_and_short_tracks(knots: int) -> list[tuple[int, list[int]]]:
    segments = knots - ORDER + 1
    long = [(0, list(range(1, segments, 2))) for _ in range(5)]  # all start in the first frame, as imu_april's corners
    short = [(s, [s + 1, s + 2]) for s in range(3, segments - 2, 2)]
    return long + short


@pytest.mark.parametrize("damping", [1e-4, 1.0])
@pytest.mark.parametrize("globals_", [7, 0], ids=["globals", "no globals"])
def test_long_and_short_tracks_give_the_dense_step(damping, globals_, always_planned):
    # No globals (every one frozen): the border's global rows were reshaped to (-1, 0), which raises.
    structured, dense = _pair(60, globals_, _long_and_short_tracks(60))
    found = structured.step(damping)
    expected = dense.step(damping)
    plan = structured._plan
    assert plan is not None and dense._plan is None
    # The first segment's knots (the long tracks' references) and the 5 long landmarks go to the border;
    # the short tracks span 6 knots, so the band is 8 wide (widths double from the order).
    assert plan.width == 8 and plan.band_knots.tolist() == list(range(4, 60))
    assert plan.long.tolist() == list(range(5)) and plan.short.numel() == len(_long_and_short_tracks(60)) - 5
    for got, want in zip(found, expected):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-12)


def test_short_tracks_alone_widen_the_band_instead_of_a_border(always_planned):
    tracks = [(s, [s + 2, s + 5, s + 6]) for s in range(0, 100, 3)]  # 7 to 10 knots from reference to last
    structured, dense = _pair(110, 5, tracks, seed=1)
    found, expected = structured.step(1e-3), dense.step(1e-3)
    plan = structured._plan
    assert plan is not None and plan.width > ORDER
    assert plan.long.numel() == 0 and plan.border_columns.numel() == 5  # the globals alone
    for got, want in zip(found, expected):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-12)


def test_an_indefinite_system_gives_no_step_either_way(always_planned):
    structured, dense = _pair(60, 7, _long_and_short_tracks(60))
    for system in (structured, dense):
        _shift_diagonal(system, 100, -1e6)  # a band knot's entry
    assert dense.step(1e-4) is None
    assert structured.step(1e-4) is None and structured._plan is not None
    structured, dense = _pair(60, 7, _long_and_short_tracks(60))
    for system in (structured, dense):
        _shift_diagonal(system, structured.h_xx.shape[0] - 1, -1e6)  # a global's, in the border
    assert dense.step(1e-4) is None and structured.step(1e-4) is None


def test_the_plan_declines_a_system_coupled_everywhere(always_planned):
    every = [(0, list(range(1, 17))), (16, list(range(0, 16)))] + [(s, [16 - s]) for s in range(17)]
    structured, _ = _pair(20, 3, every)
    assert _band_border.plan(structured.h_xx, structured.coupling, 20, ORDER) is None


def test_the_cost_model_takes_long_tracks_and_leaves_small_systems_dense():
    # imu_april's shape at a smaller scale: 400 knots, every long track starting in the first frame.
    long = [(0, list(range(1, 397, 3))) for _ in range(20)]
    structured, dense = _pair(400, 6, long, seed=2)
    assert structured.h_xx.shape[0] > _band_border._MIN_COLUMNS
    plan = _band_border.plan(structured.h_xx, structured.coupling, 400, ORDER)
    assert plan is not None and plan.width == ORDER and plan.long.numel() == 20
    for got, want in zip(structured.step(1e-3), dense.step(1e-3)):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-12)
    small, _ = _pair(60, 7, _long_and_short_tracks(60))
    assert _band_border.plan(small.h_xx, small.coupling, 60, ORDER) is None


def test_a_track_seen_far_from_itself_stays_in_the_border(always_planned):
    # Observed 1 and 10 segments after its reference: its Schur complement would couple knot s + 4 (in
    # a band 8 wide) with s + 12 and s + 13, further than the band reaches, so it stays an unknown.
    # Tracks 5 segments long couple knots s and s + 8: exactly the band's reach, so s goes to the border.
    tracks = [(0, list(range(1, 197, 5))) for _ in range(5)] + [(s, [s + 1, s + 10]) for s in (20, 90, 150)]
    tracks += [(s, [s + 5]) for s in (40, 120)]
    structured, dense = _pair(200, 4, tracks, seed=3)
    plan = _band_border.plan(structured.h_xx, structured.coupling, 200, ORDER, widths=[8])
    assert plan is not None and plan.width == 8 and plan.long.tolist() == list(range(10))
    assert {40, 120} <= set((plan.border_columns[plan.border_columns < 6 * 200] // 6).tolist())
    h, d = structured, 1e-3
    scale_x, scale_l = (torch.where(x > 0, x, torch.ones_like(x)) for x in (h.h_xx.diagonal(), h.h_ll))
    found = _band_border.step(plan, h.h_xx, h.g_x, h.h_ll, h.g_l, h.coupling, d * scale_x, d * scale_l)
    for got, want in zip(found, dense.step(d)):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-12)


def test_short_tracks_across_a_border_knot_give_the_dense_step(always_planned):
    # Knot 40 goes to the border (its track reaches 8 knots on), and short tracks on either side of
    # it are eliminated into the band: their Schur complements straddle it, so their band blocks sit
    # fewer band positions apart than knots apart, and their rows reach it in the edge.
    tracks = [(40, [45])] + [(s, [s + 1, s + 2]) for s in range(33, 46)] + [(s, [s + 2]) for s in range(60, 180, 4)]
    structured, dense = _pair(200, 4, tracks, seed=5)
    plan = _band_border.plan(structured.h_xx, structured.coupling, 200, ORDER, widths=[8])
    assert plan is not None and 40 in (plan.border_columns[plan.border_columns < 6 * 200] // 6).tolist()
    assert plan.long.tolist() == [0] and plan.short.numel() == len(tracks) - 1
    h, d = structured, 1e-3
    scale_x, scale_l = (torch.where(x > 0, x, torch.ones_like(x)) for x in (h.h_xx.diagonal(), h.h_ll))
    found = _band_border.step(plan, h.h_xx, h.g_x, h.h_ll, h.g_l, h.coupling, d * scale_x, d * scale_l)
    for got, want in zip(found, dense.step(d)):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("planned", [True, False], ids=["band and border", "dense"])
def test_the_globals_columns_are_those_of_the_inverse_of_the_whole_damped_system(planned, monkeypatch):
    # The columns the formal covariance reads (solvers.landmark_global_covariance): the inverse of the
    # whole matrix with the holds on its diagonal, control poses and landmarks too, at the globals' columns.
    if planned:
        monkeypatch.setattr(_band_border, "_BAND_FLOP_COST", 1.0)
        monkeypatch.setattr(_band_border, "_ADVANTAGE", 1.0)
        monkeypatch.setattr(_band_border, "_MIN_COLUMNS", 0)
    structured, dense = _pair(60, 7, _long_and_short_tracks(60), seed=3)
    generator = torch.Generator().manual_seed(5)
    hold_x = torch.rand(dense.h_xx.shape[0], generator=generator, dtype=F64)
    hold_l = torch.rand(dense.h_ll.shape[0], generator=generator, dtype=F64)
    found_x, found_l = structured.globals_columns(hold_x, hold_l)
    assert (structured._plan is not None) == planned
    h_xx, h_lx, h_ll = dense.h_xx, dense.coupling.to_dense(), dense.h_ll
    whole = torch.cat([torch.cat([h_xx, h_lx.T], -1), torch.cat([h_lx, torch.diag(h_ll)], -1)], -2)
    whole = whole + torch.diag(torch.cat([hold_x, hold_l]))
    n = h_xx.shape[0]
    inverse = torch.linalg.inv(whole)[:, n - 7 : n]
    torch.testing.assert_close(found_x, inverse[:n], rtol=1e-8, atol=1e-12 * float(inverse.abs().max()))
    torch.testing.assert_close(found_l, inverse[n:], rtol=1e-8, atol=1e-12 * float(inverse.abs().max()))
