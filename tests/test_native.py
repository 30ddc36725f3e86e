"""The C loop of the closed-form spline Jacobians (torchspline._native) against the eager code, its
fallbacks, and its build."""

from __future__ import annotations

import math
import shutil

import pytest
import torch
from helpers import CountingLibrary, motion_poses

from torchspline import SE3Spline, SplitSpline, _native
from torchspline.lie import exp_se3

F64 = torch.float64
needs_compiler = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")


def _spline(order: int, batch: tuple[int, ...], motion: str) -> SE3Spline:
    return SE3Spline.from_poses(motion_poses(order + 6, motion, batch=batch, seed=order), dt=0.2, t0=0.1, order=order)


@needs_compiler
def test_the_native_loop_is_built_where_a_compiler_is():
    # Where cc exists (the CI machine), a broken C source must fail here, not fall back in silence.
    assert _native.available()


@needs_compiler
@pytest.mark.parametrize("order", [2, 3, 4, 5, 8])
@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
@pytest.mark.parametrize("derivatives", [0, 1, 2])
@pytest.mark.parametrize("motion", ["random", "still", "near_pi"])
def test_native_local_jacobians_equal_the_eager_code(order, batch, derivatives, motion, monkeypatch):
    spline = _spline(order, batch, motion)
    start, end = spline.time_range
    shared = torch.linspace(start, end, 37, dtype=F64)
    # Times shared by the batch, and two rows of times broadcast against the spline's batch.
    for t in (shared, torch.stack([shared, shared.flip(0)]).reshape(2, *([1] * len(batch)), 37)):
        with torch.no_grad():
            native = spline.local_jacobians(t, derivatives)
            monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
            eager = spline.local_jacobians(t, derivatives)
            monkeypatch.delenv("TORCHSPLINE_NATIVE")
        assert torch.equal(native[0], eager[0])
        for got, expected in zip(native[1:], eager[1:]):
            assert got.shape == expected.shape and got.dtype == F64
            scale = float(expected.abs().max().clamp_min(1.0))
            assert (got - expected).abs().max() <= 1e-12 * scale


@needs_compiler
@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
@pytest.mark.parametrize("motion", ["random", "still", "small", "near_pi", "turns"])
def test_native_control_poses_and_relative_vectors_equal_the_eager_code(batch, motion, monkeypatch):
    # "still": every relative rotation zero; "small": 1e-4 rad (both small-angle branches);
    # "near_pi": 3 rad between neighbours (log's near-pi branch); "turns": exactly pi about one axis
    # and then another, where the axis's sign is whatever the rounding gives: the rotations must
    # agree, not the sign. Random increments on the references for "random" and "small".
    if motion == "turns":
        tangent = torch.zeros(*batch, 5, 6, dtype=F64)
        tangent[..., 1::2, 3] = math.pi
        tangent[..., 2, 4] = math.pi
        tangent[..., 3, 5] = 0.5 * math.pi
        poses = exp_se3(tangent)
        spline = SE3Spline.from_poses(poses, dt=0.2, t0=0.1)
    else:
        spline = _spline(4, batch, "still" if motion == "small" else motion)
    with torch.no_grad():
        if motion in ("random", "small"):
            spline.control_tangent.normal_(generator=torch.Generator().manual_seed(3)).mul_(0.3 if motion == "random" else 1e-4)
        native = spline._control_parts()
        native_relative = spline.relative_tangents(*native)
        native_linearisation = spline.relative_linearisation()
        monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
        eager = spline._control_parts()
        eager_relative = spline.relative_tangents(*eager)
        eager_linearisation = spline.relative_linearisation()
        monkeypatch.delenv("TORCHSPLINE_NATIVE")
    # The linearisation's Jacobians where the vectors agree (at exactly pi their sign is the rounding's).
    same = (native_relative - eager_relative).abs().amax(-1) <= 1e-12
    assert bool(same.any()) and torch.equal(native_linearisation[0], native_relative)
    for got, expected in zip(native_linearisation, eager_linearisation):
        scale = expected.abs().max().clamp_min(1.0)
        assert got.shape == expected.shape and (got - expected)[same].abs().max() <= 1e-12 * scale
    for got, expected in zip(native, eager):
        assert got.shape == expected.shape and (got - expected).abs().max() <= 1e-14 * expected.abs().max().clamp_min(1.0)
    assert native_relative.shape == eager_relative.shape == (*batch, spline.num_knots - 1, 6)
    assert (exp_se3(native_relative) - exp_se3(eager_relative)).abs().max() <= 1e-12
    assert (native_relative - eager_relative).abs().max() <= 1e-12 or motion == "turns"
    assert bool((native_relative[..., 3:].norm(dim=-1) <= math.pi + 1e-12).all())
    with pytest.raises(ValueError, match="expected tangents"):
        _native.se3_control(torch.zeros(3, 5, dtype=F64), spline.reference_poses)
    with pytest.raises(ValueError, match="expected rotations"):
        _native.se3_relative(native[0][..., :2, :], native[1])


@needs_compiler
def test_native_loops_fall_back_where_they_do_not_apply(monkeypatch):
    spline = _spline(4, (), "random")
    t = torch.linspace(*spline.time_range, 11, dtype=F64)
    assert _native.available()
    library = CountingLibrary(_native._library)
    monkeypatch.setattr(_native, "_library", library)
    with torch.no_grad():
        spline.local_jacobians(t, 2)
        spline.evaluate(t, 2)
    control = ["torchspline_se3_control", "torchspline_se3_relative_linearisation", "torchspline_se3_relative"]
    expected = [*control[:2], "torchspline_se3_local_jacobians", control[0], control[2], "torchspline_se3_evaluate"]
    assert library.calls == expected
    # A graph through the control poses (grad mode on): eager, and the results carry it.
    assert spline.local_jacobians(t, 2)[3].requires_grad and spline.evaluate(t, 2).pose.requires_grad
    # Inside torch.func (wrapped tensors), float32, a SplitSpline, switched off, or an order above the
    # spline loops' 8: eager (the control poses of an order above 8 in C).
    torch.func.jacfwd(lambda c: torch.func.functional_call(spline, {"control_tangent": c}, (t, 2)).pose)(spline.control_tangent)
    assert len(library.calls) == 6
    with torch.no_grad():
        rotation_k, position_k = spline._control_parts()
        segment, u = torch.zeros(11, dtype=torch.int64), torch.full((11,), 0.5, dtype=F64)
        basis = [[u] * 3] * 4
        refused, linearisation = [], spline.relative_linearisation()
        torch.func.vmap(lambda r: refused.append(_native.se3_local_jacobians(segment, basis, r, position_k, linearisation, 2)) or r.sum())(
            rotation_k.unsqueeze(0)
        )
        assert refused == [None]
        single = SE3Spline.from_poses(spline.reference_poses.float(), dt=0.2, t0=0.1)
        single.local_jacobians(t, 2), single.evaluate(t, 2)
        split = SplitSpline.from_poses(spline.reference_poses, dt=0.2, t0=0.1)
        split.evaluate(t, 2)
        long_order = _spline(9, (), "random")
        long_order.local_jacobians(torch.linspace(*long_order.time_range, 5, dtype=F64), 2)
        long_order.evaluate(torch.linspace(*long_order.time_range, 5, dtype=F64), 2)
        monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
        spline.local_jacobians(t, 2), spline.evaluate(t, 2)
    assert len([name for name in library.calls if name not in control]) == 2


@needs_compiler
@pytest.mark.parametrize("order", [2, 4, 8])
@pytest.mark.parametrize("batch", [(), (3,)])
@pytest.mark.parametrize("derivatives", [0, 1, 2])
def test_native_evaluation_equals_the_eager_code(order, batch, derivatives, monkeypatch):
    spline = _spline(order, batch, "random")
    start, end = spline.time_range
    # Times shared by the batch, one row of times per batch element, and two rows of times (broadcast
    # against an unbatched spline, or against a batch of 3 as (2, 1) rows); the range's ends included.
    shared = torch.linspace(start, end, 29, dtype=F64)
    rows = shared.expand(*batch, 29) + 0.0
    two = torch.stack([shared, shared.flip(0)]).reshape(2, *([1] * len(batch)), 29)
    for t in (shared, rows, two):
        with torch.no_grad():
            native = spline.evaluate(t, derivatives)
            monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
            eager = spline.evaluate(t, derivatives)
            monkeypatch.delenv("TORCHSPLINE_NATIVE")
        for got, expected in zip(native, eager):
            assert (got is None) == (expected is None)
            if got is not None:
                assert got.shape == expected.shape
                assert (got - expected).abs().max() <= 1e-12 * float(expected.abs().max().clamp_min(1.0))


@needs_compiler
def test_native_loop_builds_into_an_empty_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHSPLINE_CACHE", str(tmp_path))
    monkeypatch.setattr(_native, "_library", False)
    assert _native.available()
    assert sorted(p.name.rsplit(".", 1)[-1] for p in tmp_path.iterdir()) == ["sha256", "so"]  # the library and its marker


@needs_compiler
def test_a_relative_cache_directory_is_loaded_from(tmp_path, monkeypatch):
    # TORCHSPLINE_CACHE=. gave dlopen a bare file name, which it looks up on the loader's search path:
    # the loops were off (a warning) and built again in every process.
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TORCHSPLINE_CACHE", ".")
    monkeypatch.setattr(_native, "_library", False)
    assert _native.available()
    (library,) = tmp_path.glob("*.so")
    built = library.stat().st_mtime_ns
    monkeypatch.setattr(_native, "_library", False)  # as a new process finds the cache
    assert _native.available()
    assert library.stat().st_mtime_ns == built  # loaded, not built again


@needs_compiler
@pytest.mark.parametrize("damage", ["truncated", "empty", "no marker"])
def test_a_damaged_cached_library_is_built_again(tmp_path, damage, monkeypatch):
    # Loading a truncated library kills the process (SIGBUS): a file whose marker does not match its
    # hash is never loaded, it is built again.
    monkeypatch.setenv("TORCHSPLINE_CACHE", str(tmp_path))
    monkeypatch.setattr(_native, "_library", False)
    assert _native.available()
    (library,) = tmp_path.glob("*.so")
    whole = library.read_bytes()
    if damage == "no marker":
        _native._marker(library).unlink()
    else:  # a new file: writing into the one this process has mapped would fault here
        library.unlink()
        library.write_bytes(whole[:4096] if damage == "truncated" else b"")
    assert not _native._intact(library)
    monkeypatch.setattr(_native, "_library", False)
    assert _native.available()
    assert _native._intact(library) and len(library.read_bytes()) == len(whole)


@needs_compiler
def test_no_home_directory_with_a_cache_set(tmp_path, monkeypatch):
    # Containers with arbitrary uids have no home: TORCHSPLINE_CACHE alone must do; without it the
    # eager code, with a warning.
    from pathlib import Path

    def no_home():
        raise RuntimeError("Could not determine home directory.")

    monkeypatch.setattr(Path, "home", staticmethod(no_home))
    monkeypatch.setenv("TORCHSPLINE_CACHE", str(tmp_path))
    monkeypatch.setattr(_native, "_library", False)
    assert _native.available()
    monkeypatch.delenv("TORCHSPLINE_CACHE")
    monkeypatch.setattr(_native, "_library", False)
    with pytest.warns(UserWarning, match="home directory"):
        assert not _native.available()
    monkeypatch.setattr(_native, "_library", False)


@needs_compiler
def test_the_c_loops_check_the_control_data_and_take_no_queries(monkeypatch):
    spline, other = _spline(4, (), "random"), _spline(2, (), "random")  # 10 and 8 knots
    start, end = spline.time_range
    t = torch.tensor([start, end], dtype=F64)
    with torch.no_grad():
        with pytest.raises(ValueError, match="expected control data of 10 knots"):
            spline.local_jacobians(t, 2, linearisation=other.relative_linearisation())  # it segfaulted
        for empty in (torch.zeros(0, dtype=F64), torch.zeros(2, 0, dtype=F64)):
            native = spline.evaluate(empty, 2), spline.local_jacobians(empty, 2)
            monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
            eager = spline.evaluate(empty, 2), spline.local_jacobians(empty, 2)
            monkeypatch.delenv("TORCHSPLINE_NATIVE")
            assert native[0].pose.shape == eager[0].pose.shape and [x.shape for x in native[1]] == [x.shape for x in eager[1]]


@needs_compiler
def test_the_c_loops_take_int64_segments_only():
    spline = _spline(4, (), "random")
    with torch.no_grad():
        rotation_k, position_k = spline._control_parts()
        linearisation = spline.relative_linearisation()
    basis = [[torch.full((5,), 0.5, dtype=F64)] * 3] * 4
    segment = torch.arange(5)
    assert _native.se3_local_jacobians(segment, basis, rotation_k, position_k, linearisation, 2) is not None
    with pytest.raises(ValueError, match="expected int64 segments, got torch.int32"):  # it segfaulted
        _native.se3_local_jacobians(segment.int(), basis, rotation_k, position_k, linearisation, 2)


@needs_compiler
def test_a_cc_with_arguments_builds(tmp_path, monkeypatch):
    # CC="ccache gcc" or "gcc -m64", as CI machines set it, was looked up as one program name: the C
    # loops were off without a word.
    monkeypatch.setenv("TORCHSPLINE_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "cc -DTORCHSPLINE_UNUSED_MACRO=1")
    monkeypatch.setattr(_native, "_library", False)
    assert _native._compiler() == [shutil.which("cc"), "-DTORCHSPLINE_UNUSED_MACRO=1"]
    assert _native.available()


def test_no_compiler_means_the_eager_code(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHSPLINE_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "no-such-compiler")
    monkeypatch.setattr(_native, "_library", False)
    with pytest.warns(UserWarning, match="CC='no-such-compiler' names no compiler"):
        assert not _native.available()
    spline = _spline(4, (), "random")
    with torch.no_grad():
        out = spline.local_jacobians(torch.linspace(*spline.time_range, 5, dtype=F64), 2)
    assert out[3].shape == (5, 18, 24)
