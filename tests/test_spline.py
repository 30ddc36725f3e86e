"""Tests of torchspline.spline: values against an independent reference, time derivatives against
finite differences, Jacobians against tangent-space central differences, batches, singularities,
time handling and the parametrisation."""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
import torch
from helpers import cox_de_boor, motion_poses, pose_error, random_walk_poses, reference_pose

from conftest import tolerance
from torchspline import RdSpline, SE3Spline, SplitSpline, TimeRangeError
from torchspline.errors import ShapeError
from torchspline.lie import exp_se3, exp_so3, log_so3, vee_so3

CLASSES = [SE3Spline, SplitSpline]
ORDERS = [2, 3, 4, 5, 6, 7]
F64 = torch.float64


def interior_times(spline, count: int, seed: int = 0) -> torch.Tensor:
    """Random times that stay 1e-3 segment away from knots (where derivatives of low orders jump)."""
    gen = torch.Generator().manual_seed(seed)
    segment = torch.randint(0, spline.num_segments, (count,), generator=gen)
    u = 0.001 + 0.998 * torch.rand(count, generator=gen, dtype=F64)
    return spline.t0 + (segment + u) * spline.dt


@pytest.mark.parametrize("cls", CLASSES)
@pytest.mark.parametrize("order", ORDERS)
def test_pose_matches_independent_reference(cls, order):
    poses = random_walk_poses(order + 4, seed=order)
    spline = cls.from_poses(poses, dt=0.2, t0=-0.3, order=order)
    t = interior_times(spline, 12)
    got = spline.evaluate(t, derivatives=0).pose
    expected = torch.stack([reference_pose(poses, ti.item(), order, -0.3, 0.2, split=cls is SplitSpline) for ti in t])
    assert pose_error(got, expected) < 1e-10


def test_cubic_basis_is_spline_fusion_matrix():
    # The matrix C of Lovegrove et al. 2013, eq. 4, written out by hand.
    from torchspline.basis import blending_matrix

    c = torch.tensor([[6, 0, 0, 0], [5, 3, -3, 1], [1, 3, 3, -2], [0, 0, 0, 1]], dtype=F64) / 6
    assert torch.equal(blending_matrix(4), c)


@pytest.mark.grad
@pytest.mark.parametrize("cls", CLASSES)
@pytest.mark.parametrize("order", ORDERS)
def test_time_derivatives_match_finite_differences(cls, order):
    spline = cls.from_poses(random_walk_poses(order + 5, seed=10 + order), dt=0.1, t0=2.0, order=order)
    t = interior_times(spline, 16, seed=order)
    h = 1e-6
    out, plus, minus = (spline.evaluate(t + d) for d in (0.0, h, -h))
    rot = out.pose[..., :3, :3]
    # Body angular velocity from log(R(t)^T R(t +- h)), as basalt's velocity test.
    w_fd = (log_so3(rot.mT @ plus.pose[..., :3, :3]) - log_so3(rot.mT @ minus.pose[..., :3, :3])) / (2 * h)
    v_fd = (plus.pose[..., :3, 3] - minus.pose[..., :3, 3]) / (2 * h)
    dw_fd = (plus.angular_velocity_body - minus.angular_velocity_body) / (2 * h)
    a_fd = (plus.velocity_world - minus.velocity_world) / (2 * h)
    scale = 1.0 + out.acceleration_world.abs().max().item()
    assert torch.allclose(out.angular_velocity_body, w_fd, atol=1e-6 * scale)
    assert torch.allclose(out.velocity_world, v_fd, atol=1e-6 * scale)
    assert torch.allclose(out.angular_acceleration_body, dw_fd, atol=1e-5 * scale)
    assert torch.allclose(out.acceleration_world, a_fd, atol=1e-5 * scale)


@pytest.mark.parametrize("cls", CLASSES)
def test_only_requested_derivatives_are_returned(cls):
    spline = cls.from_poses(random_walk_poses(6), dt=0.1)
    t = interior_times(spline, 5)
    full = spline.evaluate(t, derivatives=2)
    for k in (0, 1):
        out = spline.evaluate(t, derivatives=k)
        assert (out.angular_velocity_body is None) == (k < 1) and (out.velocity_world is None) == (k < 1)
        assert out.angular_acceleration_body is None and out.acceleration_world is None
        assert torch.equal(out.pose, full.pose)
    assert all(x is not None for x in full)


def _outputs(spline, t) -> torch.Tensor:
    out = spline.evaluate(t, derivatives=2)
    return torch.cat([out.pose[..., :3, :].flatten(-2), *out[1:]], dim=-1)


@pytest.mark.grad
@pytest.mark.parametrize("cls", CLASSES)
@pytest.mark.parametrize("order", [2, 4, 6])
def test_jacobian_matches_tangent_central_differences(cls, order):
    k = order + 5
    poses = random_walk_poses(k, seed=20 + order)
    spline = cls.from_poses(poses, dt=0.1, order=order)
    t = interior_times(spline, 6, seed=order)
    jac = torch.autograd.functional.jacobian(lambda d: _outputs(_with_tangent(spline, d), t), spline.control_tangent.detach())
    h = 1e-6
    segment = ((t - spline.t0) / spline.dt).floor().long()
    for knot in range(k):
        for axis in range(6):
            delta = torch.zeros(k, 6, dtype=F64)
            delta[knot, axis] = h
            perturbed = [cls.from_poses(_perturb(poses, s * delta, cls), dt=0.1, order=order) for s in (1, -1)]
            fd = (_outputs(perturbed[0], t) - _outputs(perturbed[1], t)) / (2 * h)
            assert torch.allclose(jac[..., knot, axis], fd, atol=1e-5 * (1 + fd.abs().max().item()))
        outside = (knot < segment) | (knot > segment + order - 1)
        assert torch.all(jac[outside][..., knot, :] == 0), "the Jacobian must vanish outside the support"


def _perturb(poses: torch.Tensor, delta: torch.Tensor, cls) -> torch.Tensor:
    if cls is SE3Spline:
        return exp_se3(delta) @ poses
    out = poses.clone()
    out[..., :3, :3] = exp_so3(delta[..., 3:]) @ poses[..., :3, :3]
    out[..., :3, 3] += delta[..., :3]
    return out


def _with_tangent(spline, tangent):
    clone = type(spline).from_poses(spline.reference_poses, spline.dt, spline.t0, spline.order)
    del clone.control_tangent
    clone.control_tangent = tangent
    return clone


@pytest.mark.grad
@pytest.mark.parametrize("cls", CLASSES)
@pytest.mark.parametrize("order", [2, 4, 5])
@pytest.mark.parametrize("batch", [(), (2,)])
def test_evaluate_local_gives_the_control_pose_jacobian_blocks(cls, order, batch):
    # evaluate_local is a first-order expansion: its value at zero and its Jacobian there must equal
    # evaluate's value and the blocks of evaluate's Jacobian w.r.t. the control poses' left increments.
    spline = cls.from_poses(random_walk_poses(order + 5, step=0.6, seed=order, batch=batch), dt=0.2, t0=0.1, order=order)
    start, end = spline.time_range
    t = torch.linspace(start, end, 23, dtype=torch.float64)

    def outputs(evaluation):
        pose = evaluation.pose
        return torch.cat([pose[..., :3, :].flatten(-2), *evaluation[1:]], -1)

    local, segment = spline.evaluate_local(t, torch.zeros(order, 6, dtype=torch.float64), 2)
    assert torch.allclose(outputs(local), outputs(spline.evaluate(t, 2)), atol=1e-12)
    zero = torch.zeros(order, 6, dtype=torch.float64)
    jac_local = torch.func.jacfwd(lambda d: outputs(spline.evaluate_local(t, d, 2)[0]))(zero)
    tangent = torch.zeros_like(spline.control_tangent)
    jac_full = torch.func.jacfwd(lambda c: outputs(torch.func.functional_call(spline, {"control_tangent": c}, (t, 2))))(tangent)
    # jac_full: (*batch, M, out, *batch, K, 6); take each query's own batch element and segment's poses.
    m, flat = t.shape[0], max(1, math.prod(batch))
    width = jac_local.shape[-3]
    full = jac_full.reshape(flat, m, width, flat, spline.num_knots, 6)
    local_flat = jac_local.reshape(flat, m, width, order, 6)
    seg = segment.expand(*batch, m).reshape(-1, m)
    for b in range(local_flat.shape[0]):
        for i in range(m):
            blocks = full[b, i, :, b, seg[b, i] : seg[b, i] + order, :]
            assert torch.allclose(local_flat[b, i], blocks, atol=1e-9), (b, i)
            rest = full[b, i, :, b].clone()
            rest[:, seg[b, i] : seg[b, i] + order] = 0
            assert rest.abs().max() < 1e-12


@pytest.mark.grad
@pytest.mark.parametrize("cls", CLASSES)
@pytest.mark.parametrize("motion", ["random", "still", "near_pi"])
def test_relative_linearisation_equals_autodiff(cls, motion):
    # The closed-form Jacobians of the blended vectors against forward mode of pair_tangents through
    # apply_increments of both poses: random steps, identical neighbours (relative vectors zero) and
    # relative rotations of 3.1 rad; batched (2, K).
    if motion == "random":
        poses = random_walk_poses(7, step=0.6, seed=3, batch=(2,))
    elif motion == "still":
        poses = exp_se3(torch.tensor([0.3, -0.2, 0.1, 0.4, 0.5, -0.6], dtype=F64)).expand(2, 7, 4, 4)
    else:
        turns = torch.zeros(2, 7, 6, dtype=F64)
        turns[..., 4] = 3.1 * torch.arange(7, dtype=F64)
        turns[..., 1] = 0.7 * torch.arange(7, dtype=F64)
        poses = exp_se3(turns)
    spline = cls.from_poses(poses, dt=0.2)
    linearisation = spline.relative_linearisation()
    earlier, later = spline.reference_poses[:, :-1], spline.reference_poses[:, 1:]

    def pair(increment_a, increment_b):
        return spline.pair_tangents(*spline.apply_increments(increment_a, earlier), *spline.apply_increments(increment_b, later))

    zero = torch.zeros(2, 6, 6, dtype=F64)
    d_a, d_b = torch.func.jacfwd(pair, argnums=(0, 1))(zero, zero)
    # Each pair depends only on its own increments: the diagonal of (2, 6, 6, 2, 6, 6).
    d_a = d_a.diagonal(dim1=0, dim2=3).diagonal(dim1=0, dim2=2).permute(2, 3, 0, 1)
    d_b = d_b.diagonal(dim1=0, dim2=3).diagonal(dim1=0, dim2=2).permute(2, 3, 0, 1)
    assert torch.allclose(linearisation.relative, pair(zero, zero), atol=1e-14)
    assert (linearisation.jacobian_earlier - d_a).abs().max() < 1e-11
    assert (linearisation.jacobian_later - d_b).abs().max() < 1e-11


@pytest.mark.grad
@pytest.mark.parametrize("order", [2, 4, 5])
@pytest.mark.parametrize("batch", [(), (2,)])
@pytest.mark.parametrize("derivatives", [0, 1, 2])
@pytest.mark.parametrize("motion", ["random", "still", "near_pi"])
def test_closed_form_local_jacobians_equal_autodiff(order, batch, derivatives, motion):
    # SE3Spline.local_jacobians against forward-mode autodiff of evaluate_local (increments) and of
    # evaluate (time), with the rotation as the body-frame error vee(R_0^T R); also at rest (every
    # relative vector zero: the small-angle branches) and with relative rotations near pi.
    spline = SE3Spline.from_poses(motion_poses(order + 5, motion, batch=batch, seed=order), dt=0.2, t0=0.1, order=order)
    start, end = spline.time_range
    t = torch.linspace(start, end, 23, dtype=torch.float64)
    segment, rotation, value, d_local, d_time = spline.local_jacobians(t, derivatives)
    fields = ["angular_velocity_body", "velocity_world", "angular_acceleration_body", "acceleration_world"][: 2 * derivatives]

    def outputs(evaluation):
        error = vee_so3(rotation.mT @ evaluation.pose[..., :3, :3])
        return torch.cat([error, evaluation.pose[..., :3, 3], *(getattr(evaluation, f) for f in fields)], -1)

    zero = torch.zeros(order, 6, dtype=F64)
    local, local_segment = spline.evaluate_local(t, zero, derivatives)
    assert torch.equal(segment, local_segment.expand(segment.shape))
    assert torch.allclose(rotation, local.pose[..., :3, :3], atol=1e-12)
    assert torch.allclose(value, outputs(local), atol=1e-10)
    expected_local = torch.func.jacfwd(lambda d: outputs(spline.evaluate_local(t, d, derivatives)[0]))(zero).flatten(-2)
    scale = expected_local.abs().amax().clamp_min(1.0)
    assert (d_local - expected_local).abs().max() < 1e-11 * scale
    # Time, inside the range and off the knots (the range's clamp, and order 2's kinks, have no
    # derivative there): the derivative of each output along t (one query per time: jacfwd's diagonal).
    h = 1e-6
    inside = t[1:-1] + 0.013
    _, rotation, _, _, d_time = spline.local_jacobians(inside, derivatives)
    expected_time = torch.func.jacfwd(lambda s: outputs(spline.evaluate(s, 2)))(inside).diagonal(dim1=-3, dim2=-1).movedim(-1, -2)
    if derivatives == 2:  # the third derivative is beyond evaluate: central differences of the second
        ahead, behind = spline.evaluate(inside + h, 2), spline.evaluate(inside - h, 2)
        third = [(getattr(ahead, f) - getattr(behind, f)) / (2 * h) for f in fields[2:]]
        expected_time = torch.cat([expected_time[..., :12], *third], -1)
    d_time, expected_time = d_time.detach(), expected_time.detach()
    assert torch.allclose(d_time, expected_time, atol=1e-6 * float(expected_time.abs().max().clamp_min(1.0)))


@pytest.mark.grad
@pytest.mark.parametrize("cls", CLASSES)
@pytest.mark.parametrize("order", [3, 4, 5])
def test_gradcheck_evaluation(cls, order):
    spline = cls.from_poses(random_walk_poses(order + 2, seed=30), dt=0.1, order=order)
    t = interior_times(spline, 4)
    tangent = (1e-2 * torch.randn(order + 2, 6, dtype=F64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda d: _outputs(_with_tangent(spline, d), t), (tangent,))


@pytest.mark.grad
@pytest.mark.parametrize("cls", CLASSES)
@pytest.mark.parametrize("scale", [0.0, 1e-6])
def test_equal_or_nearly_equal_control_poses(cls, scale, dtype):
    base = random_walk_poses(1, seed=40)[0]
    steps = scale * torch.randn(6, 6, dtype=F64, generator=torch.Generator().manual_seed(41))
    poses = (exp_se3(steps) @ base).to(dtype)
    spline = cls.from_poses(poses, dt=0.05)
    t = interior_times(spline, 7)
    out = spline.evaluate(t)
    if scale == 0.0:
        assert pose_error(out.pose, base.expand(7, 4, 4)) < tolerance(dtype)
        for derivative in out[1:]:
            assert derivative.abs().max() < tolerance(dtype)
    _outputs(spline, t).square().sum().backward()
    assert torch.isfinite(spline.control_tangent.grad).all()


@pytest.mark.grad
@pytest.mark.parametrize("cls", CLASSES)
def test_relative_rotation_near_pi(cls, dtype):
    # Consecutive control poses that differ by almost pi about one axis: values and gradients finite.
    axis = torch.nn.functional.normalize(torch.tensor([0.3, -0.5, 0.8], dtype=F64), dim=0)
    poses = torch.stack([exp_se3(torch.cat([torch.full((3,), 0.1 * i, dtype=F64), axis * (math.pi - 1e-4) * i])) for i in range(5)])
    spline = cls.from_poses(poses.to(dtype), dt=0.1)
    t = interior_times(spline, 9)
    values = _outputs(spline, t)
    assert torch.isfinite(values).all()
    values.sum().backward()
    assert torch.isfinite(spline.control_tangent.grad).all()


@pytest.mark.parametrize("cls", CLASSES)
@pytest.mark.parametrize("batch", [(), (1,), (2, 3)])
def test_batched_equals_looped(cls, batch):
    poses = random_walk_poses(7, seed=50, batch=batch)
    spline = cls.from_poses(poses, dt=0.1)
    t = interior_times(spline, 5)
    out = spline.evaluate(t)
    assert out.pose.shape == (*batch, 5, 4, 4) and out.acceleration_world.shape == (*batch, 5, 3)
    for index in torch.cartesian_prod(*[torch.arange(b) for b in batch]).reshape(-1, len(batch)) if batch else [()]:
        index = tuple(int(i) for i in index)
        single = cls.from_poses(poses[index], dt=0.1).evaluate(t)
        for a, b in zip(out, single):
            assert torch.allclose(a[index], b, atol=1e-12)


@pytest.mark.parametrize("cls", CLASSES)
def test_time_broadcasts_against_batch(cls):
    poses = random_walk_poses(7, seed=51, batch=(2,))
    spline = cls.from_poses(poses, dt=0.1)
    t = torch.stack([interior_times(spline, 4, seed=1), interior_times(spline, 4, seed=2)])  # (2, 4)
    out = spline.evaluate(t)
    for b in range(2):
        single = cls.from_poses(poses[b], dt=0.1).evaluate(t[b])
        assert torch.allclose(out.pose[b], single.pose, atol=1e-12)
    # (3, 1, M) times against a (2,) batch give (3, 2, M).
    assert spline.evaluate(t[:1].expand(3, 1, 4)).pose.shape == (3, 2, 4, 4, 4)


@pytest.mark.parametrize("cls", CLASSES + [RdSpline])
def test_time_range_end_included_and_outside_rejected(cls):
    k, order, dt, t0 = 8, 4, 0.25, 1.5
    spline = _make(cls, k, dt, t0, order)
    start, end = spline.time_range
    assert start == t0 and end == pytest.approx(t0 + (k - order + 1) * dt)
    inside = torch.tensor([start, end, end - 1e-9], dtype=F64)
    first = spline.evaluate(inside)[0]
    assert torch.allclose(first[1], first[2], atol=1e-7), "the end point continues the last segment"
    for bad in (start - 1e-6, end + 1e-6, math.nan):
        with pytest.raises(TimeRangeError, match=r"outside the spline's time range \[1\.5, 2\.75\]"):
            spline.evaluate(torch.tensor([start, bad], dtype=F64))


@pytest.mark.parametrize("cls", CLASSES + [RdSpline])
@pytest.mark.parametrize("t0, dt", [(1403636579.763555584, 0.1), (1.7e9 + 0.123, 1 / 30), (20_265.428, 0.001)])
def test_time_range_at_epoch_start_times(cls, t0, dt):
    # The slack was a billionth of a knot, but t0 + n dt minus t0 is off by an ulp of t0: at an epoch's
    # 1.4e9 s the documented end was refused (200 of 200 random epochs at 0.1 s knots), and int64 stamps
    # lost up to 383 ns to round(t0 * 1e9) (the spline's own first stamp was refused in 144 of 300).
    spline = _make(cls, 8, dt, t0, 4)
    start, end = spline.time_range
    assert spline.evaluate(torch.tensor([start, end], dtype=F64))[0].isfinite().all()
    with pytest.raises(TimeRangeError, match="outside the spline's time range"):
        spline.evaluate(torch.tensor([end + 1e-3 * dt], dtype=F64))
    stamp = round(t0 * 1e9)  # the recording's nanoseconds that t0 = stamp * 1e-9 came from
    for t_ns in (stamp, stamp + 1):
        assert spline.evaluate(torch.tensor([t_ns]))[0].isfinite().all()
    with pytest.raises(TimeRangeError, match="ns is outside"):
        spline.evaluate(torch.tensor([stamp - round(1e-3 * dt * 1e9)]))


@pytest.mark.parametrize("cls", CLASSES + [RdSpline])
@pytest.mark.parametrize("dt", [1 / 30, 1 / 7, 0.0123456789])
def test_the_nanosecond_nearest_either_end_is_in_range(cls, dt):
    # An end t0 + n dt between two whole nanoseconds: its nearest stamp, half a nanosecond past it,
    # was refused (66666667 ns for the end 2/30 s of 1/30 s knots from t0 = 0); two nanoseconds out are still refused.
    for t0 in (0.0, 1 / 60):
        spline = _make(cls, 5, dt, t0, 4)
        start, end = (Fraction(t) * 1_000_000_000 for t in spline.time_range)
        for stamp in (round(start), math.ceil(start), math.floor(end), round(end)):
            assert spline.evaluate(torch.tensor([stamp]))[0].isfinite().all()
        for stamp in (round(start) - 2, round(end) + 2):
            with pytest.raises(TimeRangeError, match="ns is outside"):
                spline.evaluate(torch.tensor([stamp]))


def test_a_pose_spline_fitted_to_epoch_nanoseconds_evaluates_at_them():
    from torchspline.fit import fit_pose_spline

    t_ns = 1403636579763555584 + torch.arange(0, 2_000_000_000, 10_000_000, dtype=torch.int64)
    poses = exp_se3(0.2 * torch.sin(torch.arange(len(t_ns), dtype=F64) / 20).unsqueeze(-1).expand(-1, 6))
    spline, _ = fit_pose_spline(t_ns, poses, dt=0.1)
    assert spline.evaluate(t_ns, derivatives=0).pose.isfinite().all()


def _make(cls, k, dt, t0, order):
    if cls is RdSpline:
        return RdSpline(torch.randn(k, 2, dtype=F64), dt=dt, t0=t0, order=order)
    return cls.from_poses(random_walk_poses(k), dt=dt, t0=t0, order=order)


@pytest.mark.parametrize("cls", CLASSES + [RdSpline])
def test_int64_nanoseconds_equal_float64_seconds(cls):
    spline = _make(cls, 6, 0.01, 3.0, 4)
    t_ns = torch.tensor([3_000_000_000, 3_012_345_678, 3_030_000_000], dtype=torch.int64)
    a = spline.evaluate(t_ns)
    b = spline.evaluate(t_ns.double() * 1e-9)
    assert torch.allclose(a[0], b[0], atol=1e-9)
    with pytest.raises(TimeRangeError, match="2999999999 ns"):
        spline.evaluate(torch.tensor([2_999_999_999]))


def test_bad_inputs_raise_value_errors():
    poses = random_walk_poses(5)
    with pytest.raises(ShapeError, match=r"reference_poses must have shape \(\.\.\., K, 4, 4\), got \(5, 3, 4\)"):
        SE3Spline.from_poses(poses[:, :3], dt=0.1)
    with pytest.raises(ValueError, match="at least 6 control points, got 5"):
        SE3Spline.from_poses(poses, dt=0.1, order=6)
    with pytest.raises(ValueError, match="order must be an int >= 2"):
        SplitSpline.from_poses(poses, dt=0.1, order=1)
    from torchspline.basis import blending_matrix

    for order in (0, -1, True, 2.5):  # empty matrices before
        with pytest.raises(ShapeError, match="order must be an int >= 2"):
            blending_matrix(order)
    with pytest.raises(ShapeError, match="derivatives must be 0, 1 or 2, got True"):  # was taken as 1
        SE3Spline.from_poses(poses, dt=0.1).evaluate(torch.tensor([0.05], dtype=F64), derivatives=True)
    with pytest.raises(ValueError, match="dt must be a positive number"):
        SE3Spline.from_poses(poses, dt=0.0)
    with pytest.raises(ValueError, match="t0 must be a finite number"):
        SE3Spline.from_poses(poses, dt=0.1, t0=float("nan"))
    assert SE3Spline.from_poses(poses, dt=torch.tensor(0.1, dtype=F64), t0=torch.tensor(2.0)).time_range == (2.0, 2.0 + 2 * 0.1)
    spline = SE3Spline.from_poses(poses, dt=0.1)
    with pytest.raises(ValueError, match="float64 seconds or int64 nanoseconds, got dtype torch.float32"):
        spline.evaluate(torch.tensor([0.1], dtype=torch.float32))
    with pytest.raises(ValueError, match="derivatives must be 0, 1 or 2"):
        spline.evaluate(torch.tensor([0.1], dtype=F64), derivatives=3)
    with pytest.raises(ValueError, match=r"shape \(M,\) or \(\.\.\., M\), got a scalar"):
        spline.evaluate(torch.tensor(0.1, dtype=F64))


@pytest.mark.parametrize("cls", CLASSES)
def test_recenter_keeps_the_trajectory(cls):
    spline = cls.from_poses(random_walk_poses(8, seed=60), dt=0.1)
    with torch.no_grad():
        spline.control_tangent.normal_(0, 0.3)
    t = interior_times(spline, 10)
    before = spline.evaluate(t)
    spline.recenter_()
    after = spline.evaluate(t)
    assert torch.all(spline.control_tangent == 0)
    for a, b in zip(before, after):
        assert torch.allclose(a, b, atol=1e-12)


def test_rd_spline_matches_cox_de_boor_and_derivatives():
    gen = torch.Generator().manual_seed(70)
    for order in ORDERS:
        points = torch.randn(order + 3, 2, dtype=F64, generator=gen)
        spline = RdSpline(points, dt=0.3, t0=0.5, order=order)
        t = interior_times(spline, 8)
        out = spline.evaluate(t, derivatives=2)
        expected = torch.stack([sum(cox_de_boor(ti.item(), k, order, 0.5, 0.3) * points[k] for k in range(order + 3)) for ti in t])
        assert torch.allclose(out.value, expected, atol=1e-12)
        h = 1e-6
        plus, minus = spline.evaluate(t + h, 2), spline.evaluate(t - h, 2)
        assert torch.allclose(out.first_derivative, (plus.value - minus.value) / (2 * h), atol=1e-6)
        if order > 2:
            fd = (plus.first_derivative - minus.first_derivative) / (2 * h)
            assert torch.allclose(out.second_derivative, fd, atol=1e-4 * (1 + fd.abs().max().item()))
        else:
            assert torch.all(out.second_derivative == 0)


@pytest.mark.parametrize("order", ORDERS)
def test_rd_spline_basis_weights_are_the_jacobians_in_the_control_points(order):
    # For a batch of splines, the weights of each derivative against autograd's Jacobian of the
    # evaluation in the control points: one row per time, ``order`` non-zeros in its segment's columns.
    points = torch.randn(2, order + 4, 3, dtype=F64, generator=torch.Generator().manual_seed(71))
    spline = RdSpline(points, dt=0.2, t0=-0.1, order=order)
    t = interior_times(spline, 6)
    for derivative in range(3):
        weights = spline.basis_weights(t, derivative=derivative)
        assert weights.shape == (6, order + 4)

        def evaluated(x):
            s = RdSpline(x, dt=0.2, t0=-0.1, order=order)
            del s.control_points  # the constructor copies: evaluate x itself
            s.control_points = x
            return s.evaluate(t, derivatives=2)[derivative][..., 0]

        jacobian = torch.autograd.functional.jacobian(evaluated, points[0])[..., 0]  # (M, K)
        assert torch.allclose(weights, jacobian, atol=1e-12, rtol=0)
        assert torch.allclose(weights @ points, spline.evaluate(t, derivatives=2)[derivative], atol=1e-12, rtol=0)
        assert int((weights != 0).sum(-1).max()) <= order
    with pytest.raises(ShapeError, match="0, 1 or 2"):
        spline.basis_weights(t, derivative=3)


def test_out_of_range_sequences_flags_the_sequences_that_asked():
    # Three sequences of 3 segments (0.3 s); sequence 1 padded: its own range ends at 0.2 s.
    spline = SE3Spline.from_poses(torch.eye(4, dtype=F64).repeat(3, 6, 1, 1), dt=0.1)
    inside = torch.tensor([0.05, 0.15], dtype=F64)
    cases = [
        (inside.expand(3, 2), [False, False, False]),
        (torch.tensor([[0.05, 0.15], [0.05, 0.35], [-0.01, 0.1]], dtype=F64), [False, True, True]),
        (torch.tensor([0.05, 0.31], dtype=F64), [True, True, True]),  # one query for all
        (torch.tensor([[0.05, 0.1], [0.1, 0.1], [0.1, float("nan")]], dtype=F64).expand(4, 3, 2), [False, False, True]),
    ]
    for t, expected in cases:
        with spline.out_of_range_sequences() as outside:
            out = spline.evaluate(t, derivatives=1)
        assert outside.tolist() == expected and torch.isfinite(out.pose).all()
    spline.sequence_segments = torch.tensor([3, 2, 3])
    with spline.out_of_range_sequences() as outside:
        spline.evaluate(torch.tensor([0.05, 0.25], dtype=F64))
    assert outside.tolist() == [False, True, False]
    with pytest.raises(TimeRangeError, match="own end"):  # outside the block: refused, as alone
        spline.evaluate(torch.tensor([[0.1], [0.25], [0.1]], dtype=F64))
    spline.evaluate(torch.tensor([[0.25], [0.15], [0.25]], dtype=F64))  # the others' ranges are whole
    with pytest.raises(ShapeError, match=r"int64 counts in \[1, 3\]"):
        spline.sequence_segments = torch.tensor([3, 4, 1])
    # One count per sequence: two for three were taken (and checked against the wrong limits), a list
    # raised an AttributeError.
    with pytest.raises(ShapeError, match=r"of the batch shape \(3,\), got \(2,\)"):
        spline.sequence_segments = torch.tensor([1, 2])
    with pytest.raises(ShapeError, match=r"of the batch shape \(3,\), got list"):
        spline.sequence_segments = [3, 2, 3]


def test_rd_spline_batched_and_gradcheck():
    points = torch.randn(2, 3, 7, 4, dtype=F64)
    spline = RdSpline(points, dt=0.1)
    t = interior_times(spline, 5)
    out = spline.evaluate(t, derivatives=1)
    assert out.value.shape == (2, 3, 5, 4) and out.second_derivative is None
    assert torch.allclose(out.value[1, 2], RdSpline(points[1, 2], dt=0.1).evaluate(t).value)
    p = points[0, 0].clone().requires_grad_()

    def value(x):
        s = RdSpline(points[0, 0], dt=0.1)
        del s.control_points
        s.control_points = x
        return s.evaluate(t, derivatives=2)[2]

    assert torch.autograd.gradcheck(value, (p,))


def test_float32_agrees_with_float64(device):
    poses = random_walk_poses(9, seed=80)
    t = interior_times(SE3Spline.from_poses(poses, dt=0.1), 50)
    for cls in CLASSES:
        a = cls.from_poses(poses, dt=0.1).evaluate(t)
        b = cls.from_poses(poses.to(device, torch.float32), dt=0.1).evaluate(t)
        assert b.pose.device.type == device.type and b.pose.dtype == torch.float32
        for x, y in zip(a, b):
            assert torch.allclose(x, y.double().cpu(), atol=1e-3 * (1 + x.abs().max().item()))
