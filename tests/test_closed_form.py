"""Closed-form linearisation of solver terms (``ClosedFormTerm``), against forward mode through the term."""

from __future__ import annotations

import pytest
import torch
from helpers import assert_same_systems
from torch import nn

from torchspline import SE3Spline, _native
from torchspline._term_linearisation import ClosedFormTerm
from torchspline.errors import ShapeError, TorchsplineError
from torchspline.imu import ConstantBias, Gravity, ImuIntrinsics, ImuModel, ImuNoise, SplineBias
from torchspline.lie import exp_se3
from torchspline.records import ImuMeasurements
from torchspline.residuals import ImuResidual, imu_term, pose_term
from torchspline.solvers._system import _global_parameters, _linearise
from torchspline.spline import RdSpline

F64 = torch.float64
NOISE = ImuNoise(2.0e-3, 3.0e-3, 1.7e-4, 2.0e-5, 200.0)


def imu_problem(batch: tuple[int, ...], free_gravity: bool = False, bias: str = "constant", intrinsics: bool = False, seed: int = 0):
    """A spline of batch shape ``batch`` away from its references, and an IMU with every parameter
    estimated and away from zero: a lever arm, a rotated extrinsic with a non-zero tangent, a time
    shift, a tilted gravity, biases; measurements that do not fit (residuals of all sizes)."""
    gen = torch.Generator().manual_seed(seed)
    knots, samples = 14, 120
    poses = exp_se3(0.4 * torch.randn(*batch, knots, 6, generator=gen, dtype=F64))
    spline = SE3Spline.from_poses(poses, dt=0.1)
    with torch.no_grad():
        spline.control_tangent.normal_(0.0, 1e-2, generator=gen)
    extrinsic = exp_se3(torch.tensor([0.05, -0.03, 0.02, 0.3, 0.2, -0.1], dtype=F64)).expand(*batch, 4, 4)
    gravity = torch.tensor([0.5, -0.3, -9.78], dtype=F64).expand(*batch, 3)
    if bias == "constant":
        biases = [ConstantBias(0.05 * torch.randn(*batch, 3, generator=gen, dtype=F64)) for _ in range(2)]
    else:
        biases = [SplineBias(RdSpline(0.05 * torch.randn(*batch, 8, 3, generator=gen, dtype=F64), dt=0.25, t0=-0.2)) for _ in range(2)]
    imu = ImuModel(
        NOISE,
        gravity=Gravity(gravity, free=free_gravity),
        gyroscope_bias=biases[0],
        accelerometer_bias=biases[1],
        T_body_imu=extrinsic,
        timeshift_spline_imu=torch.full(batch, 0.004, dtype=F64) if batch else 0.004,
        intrinsics=ImuIntrinsics(batch) if intrinsics else None,
        estimate_extrinsic=True,
        estimate_timeshift=True,
    )
    with torch.no_grad():
        imu.body_imu_tangent.normal_(0.0, 1e-2, generator=gen)
        for p in imu.gravity.parameters():
            p.add_(1e-2 * torch.randn(p.shape, generator=gen, dtype=F64))
        if intrinsics:
            imu.intrinsics.gyroscope.normal_(0.0, 1e-2, generator=gen)
    start, end = spline.time_range
    t = torch.linspace(start + 0.05, end - 0.05, samples, dtype=F64).expand(*batch, samples)
    mask = torch.rand(*batch, samples, generator=gen) > 0.2
    data = ImuMeasurements(
        t, torch.randn(*batch, samples, 3, generator=gen, dtype=F64), 9.0 * torch.randn(*batch, samples, 3, generator=gen, dtype=F64), mask
    )
    objective = nn.Module()
    objective.trajectory = spline
    objective.imu = ImuResidual(imu)
    return objective, spline, imu, data


@pytest.mark.parametrize("batch", [(), (3,)], ids=["single", "batch"])
@pytest.mark.parametrize("free_gravity", [False, True], ids=["direction", "free"])
@pytest.mark.parametrize("native", [True, False], ids=["native", "torch"])
@pytest.mark.parametrize("bias", ["constant", "spline"])
def test_closed_form_imu_term_gives_the_forward_mode_system(batch, free_gravity, native, bias, monkeypatch):
    # Masked rows, the extrinsic's tangent away from zero with a lever arm (the angular acceleration
    # and the rotation of the extrinsic both enter), the time shift through the query times, constant
    # biases or spline biases (their control points' columns through the basis); the closed form's C
    # loop (torchspline._native.imu_linearised) and its torch code.
    if not native:
        monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
    objective, spline, imu, data = imu_problem(batch, free_gravity=free_gravity, bias=bias)
    term = imu_term(data)
    assert objective.imu.linearised(spline, data) is not None

    def forward(objective, trajectory):
        return term(objective, trajectory)  # the same residuals, without the closed form

    assert_same_systems(objective, spline, term, forward)


def test_closed_form_imu_term_with_frozen_parameters():
    # Parameters that do not require grad are not globals: no columns for them.
    objective, spline, imu, data = imu_problem((2,))
    imu.body_imu_tangent.requires_grad_(False)
    imu.timeshift.requires_grad_(False)
    imu.gyroscope_bias.value.requires_grad_(False)
    term = imu_term(data)
    assert len(_global_parameters(objective, spline)) == 2
    assert_same_systems(objective, spline, term, lambda objective, trajectory: term(objective, trajectory))


@pytest.mark.parametrize("batched", ["spline bias", "constant bias", "extrinsic", "gravity"])
def test_the_c_loop_broadcasts_a_batched_sensor_part_as_the_torch_code(batched, monkeypatch):
    # One trajectory, unbatched readings, and one per-sequence part batched (3,): the rows' batch is
    # the torch code's broadcast, the C loop's residuals and Jacobians the torch code's.
    gen = torch.Generator().manual_seed(5)
    spline = SE3Spline.from_poses(exp_se3(0.4 * torch.randn(14, 6, generator=gen, dtype=F64)), dt=0.1)
    t = torch.linspace(0.05, 1.0, 50, dtype=F64)
    gyroscope, accelerometer = torch.randn(50, 3, generator=gen, dtype=F64), torch.randn(50, 3, generator=gen, dtype=F64)
    parts = {"gravity": Gravity(torch.tensor([0.0, 0.0, -9.81], dtype=F64))}
    if batched == "spline bias":
        parts["accelerometer_bias"] = SplineBias(RdSpline(0.05 * torch.randn(3, 8, 3, generator=gen, dtype=F64), dt=0.25, t0=-0.2))
    elif batched == "constant bias":
        parts["accelerometer_bias"] = ConstantBias(0.05 * torch.randn(3, 3, generator=gen, dtype=F64))
    elif batched == "extrinsic":
        parts["T_body_imu"] = exp_se3(0.1 * torch.randn(3, 6, generator=gen, dtype=F64))
    else:
        parts["gravity"] = Gravity(torch.tensor([0.0, 0.0, -9.81], dtype=F64) + 0.1 * torch.randn(3, 3, generator=gen, dtype=F64))
    imu = ImuModel(NOISE, estimate_extrinsic=True, **parts)
    with torch.no_grad():
        native = imu.linearised_residuals(spline, t, gyroscope, accelerometer)
        residuals = imu.residuals(spline, t, gyroscope, accelerometer)
        evaluation = spline.evaluate(t, 2)
        assert imu._native_rows(evaluation, t, gyroscope, accelerometer, None, jacobians=False) is not None  # the C loop ran
        monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
        expected = imu.linearised_residuals(spline, t, gyroscope, accelerometer)
    assert native.residual.shape == expected.residual.shape == (3, 50, 6)
    assert torch.allclose(torch.cat(residuals, -1), expected.residual, rtol=1e-12, atol=1e-9)
    assert torch.allclose(native.residual, expected.residual, rtol=1e-12, atol=1e-9)
    assert torch.allclose(native.d_outputs, expected.d_outputs, rtol=1e-12, atol=1e-9)
    assert [id(p) for p, _ in native.parameters] == [id(p) for p, _ in expected.parameters]
    for (_, a), (_, b) in zip(native.parameters, expected.parameters):
        assert torch.allclose(a.expand_as(b), b, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("case", ["intrinsics", "robust kernel"])
def test_no_closed_form_falls_back_to_forward_mode(case):
    from torchspline import Huber

    objective, spline, imu, data = imu_problem((), intrinsics=case == "intrinsics")
    if case == "robust kernel":
        objective.imu = ImuResidual(imu, kernel=Huber(1.0))
    assert objective.imu.linearised(spline, data) is None
    term = imu_term(data)
    assert_same_systems(objective, spline, term, lambda objective, trajectory: term(objective, trajectory))


def test_a_closed_form_term_must_evaluate_the_trajectory_once():
    objective, spline, imu, data = imu_problem(())

    def twice(objective, trajectory):
        trajectory.evaluate(data.t_s, 0)
        return objective.imu.linearised(trajectory, data)

    term = ClosedFormTerm(imu_term(data).residuals, twice)
    with pytest.raises(TorchsplineError, match="once"):
        _linearise(objective, spline, [term], _global_parameters(objective, spline))


@pytest.mark.parametrize("batch", [(), (3,)], ids=["single", "batch"])
@pytest.mark.parametrize("bias", ["constant", "spline"])
def test_closed_form_random_walk_prior_gives_the_forward_mode_system(batch, bias):
    # A term that reads no trajectory: the accelerometer bias's random-walk prior, weighted, its spline
    # control points away from zero (the residual itself enters the gradient); a constant bias's empty
    # prior adds nothing either way.
    objective, spline, imu, data = imu_problem(batch, bias=bias)
    weight = 0.7
    rw = NOISE.accelerometer_random_walk

    def prior(objective, trajectory):
        return objective.imu.imu.accelerometer_bias.random_walk_residuals(rw) * weight

    def linearise(objective, trajectory):
        return objective.imu.imu.accelerometer_bias.random_walk_linearisation(rw).scaled(torch.tensor(weight, dtype=F64))

    found = linearise(objective, spline)
    assert torch.allclose(found.residual, prior(objective, spline), rtol=1e-13, atol=0)
    assert found.residual.shape[-2] == (0 if bias == "constant" else 3 * 5)  # order - 1 nodes, 5 segments
    closed = ClosedFormTerm(prior, linearise)
    globals_ = _global_parameters(objective, spline)
    with torch.no_grad():
        system = _linearise(objective, spline, [closed], globals_)
    assert (system[4].abs().max() > 0) == (bias == "spline")  # the gradient: a test that sees the term
    assert_same_systems(objective, spline, closed, prior)


def test_a_closed_form_term_with_outputs_must_evaluate_the_trajectory_it_is_given():
    # Linearising the objective's own spline instead of the solver's recording trajectory: refused,
    # not taken for a prior that reads no trajectory.
    objective, spline, imu, data = imu_problem(())

    def elsewhere(objective, trajectory):
        return objective.imu.linearised(objective.trajectory, data)

    term = ClosedFormTerm(imu_term(data).residuals, elsewhere)
    with pytest.raises(TorchsplineError, match="did not evaluate it"):
        _linearise(objective, spline, [term], _global_parameters(objective, spline))


def test_scaled_and_masked_linearisations():
    objective, spline, imu, data = imu_problem((2,))
    found = imu.linearised_residuals(spline, data.t_s, data.gyroscope, data.accelerometer)
    factor = torch.rand(found.residual.shape, dtype=F64)
    scaled = found.scaled(factor)
    assert torch.equal(scaled.residual, found.residual * factor)
    assert torch.equal(scaled.d_outputs, found.d_outputs * factor.unsqueeze(-1))
    for (p, a), (q, b) in zip(scaled.parameters, found.parameters):
        assert p is q and torch.allclose(a, b * factor.reshape(*factor.shape, *([1] * (b.ndim - 3))))
    poisoned = found._replace(residual=found.residual.masked_fill(~data.mask.unsqueeze(-1), float("nan")))
    masked = poisoned.masked(data.mask)
    assert torch.isfinite(masked.residual).all() and (masked.residual[~data.mask] == 0).all()
    assert torch.equal(masked.residual[data.mask], found.residual[data.mask])


def test_a_closed_form_term_must_lead_with_the_batch_shape():
    objective, spline, imu, data = imu_problem((2,))

    def first_sequence(objective, trajectory):
        found = objective.imu.linearised(trajectory, data)
        return found._replace(residual=found.residual[0])

    term = ClosedFormTerm(imu_term(data).residuals, first_sequence)
    with pytest.raises(TorchsplineError, match="batch shape"):
        _linearise(objective, spline, [term], _global_parameters(objective, spline))


@pytest.mark.parametrize("batch", [(), (2,)], ids=["single", "batch"])
@pytest.mark.parametrize("frozen", [False, True], ids=["estimated", "frozen"])
@pytest.mark.parametrize("bias", ["constant", "spline"])
def test_native_imu_linearisation_equals_the_torch_code(batch, frozen, bias, monkeypatch):
    # Every field, with row weights (as the mocap fit passes them) and without.
    objective, spline, imu, data = imu_problem(batch, free_gravity=frozen, bias=bias)
    if frozen:
        for p in (imu.body_imu_tangent, imu.gravity.vector, imu.accelerometer_bias.parameter):
            p.requires_grad_(False)
    calls = []
    original = _native.imu_linearised

    def counted(*args):
        found = original(*args)
        calls.append(found is not None)
        return found

    monkeypatch.setattr(_native, "imu_linearised", counted)
    weight = torch.rand(*data.t_s.shape, 6, generator=torch.Generator().manual_seed(5), dtype=F64)
    for w in (None, weight):
        with torch.no_grad():
            native = imu.linearised_residuals(spline, data.t_s, data.gyroscope, data.accelerometer, w)
            monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
            expected = imu.linearised_residuals(spline, data.t_s, data.gyroscope, data.accelerometer, w)
            monkeypatch.delenv("TORCHSPLINE_NATIVE")
        assert native.outputs == expected.outputs
        pairs = [(native.residual, expected.residual), (native.d_outputs, expected.d_outputs)]
        assert [p for p, _ in native.parameters] == [p for p, _ in expected.parameters]
        pairs += [(a, b) for (_, a), (_, b) in zip(native.parameters, expected.parameters)]
        pairs += [(a, b) for (_, a), (_, b) in zip(native.query_time, expected.query_time)]
        assert len(native.query_time) == len(expected.query_time) == 1
        for a, b in pairs:
            assert a.shape == b.shape
            assert (a - b).abs().max() <= 1e-12 * b.abs().max().clamp_min(1.0)
    assert calls == [True, False, True, False]  # the C loop ran, and declined under TORCHSPLINE_NATIVE=0


@pytest.mark.parametrize("bias", ["constant", "spline"])
def test_native_imu_residuals_equal_the_torch_code(bias, monkeypatch):
    objective, spline, imu, data = imu_problem((2,), bias=bias)
    with torch.no_grad():
        native = imu.residuals(spline, data.t_s, data.gyroscope, data.accelerometer)
        monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
        expected = imu.residuals(spline, data.t_s, data.gyroscope, data.accelerometer)
        monkeypatch.delenv("TORCHSPLINE_NATIVE")
        monkeypatch.setattr(_native, "imu_linearised", lambda *args: pytest.fail("the C loop under grad mode"))
    for a, b in zip(native, expected):
        assert a.shape == b.shape and (a - b).abs().max() <= 1e-12 * b.abs().max()
    with_grad = imu.residuals(spline, data.t_s, data.gyroscope, data.accelerometer)  # grad mode: torch, with a graph
    assert with_grad[1].requires_grad and torch.allclose(
        with_grad[1].detach(), expected[1], rtol=0, atol=1e-12 * float(expected[1].abs().max())
    )


@pytest.mark.parametrize("batch", [(), (3,)], ids=["single", "batch"])
@pytest.mark.parametrize("weight", ["none", "mask", "per-row"])
@pytest.mark.parametrize("native", [True, False], ids=["native", "torch"])
def test_closed_form_pose_term_gives_the_forward_mode_system(batch, weight, native, monkeypatch):
    # Measured poses rotated up to about a radian from the spline's (J_r^-1 away from the identity),
    # with no weight, a mask, or per-row factors; the C loop (_native.pose_residuals) and the torch code.
    if not native:
        monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
    objective, spline, _, _ = imu_problem(batch)
    gen = torch.Generator().manual_seed(3)
    start, end = spline.time_range
    t = torch.linspace(start, end, 50, dtype=F64)
    with torch.no_grad():
        measured = spline.evaluate(t, derivatives=0).pose @ exp_se3(0.5 * torch.randn(*batch, 50, 6, generator=gen, dtype=F64))
    weights = {
        "none": None,
        "mask": torch.rand(*batch, 50, generator=gen) > 0.3,
        "per-row": torch.rand(*batch, 50, 6, generator=gen, dtype=F64),
    }[weight]
    if weight == "mask":  # lost tracking: the masked rows' poses NaN
        measured = torch.where(weights[..., None, None], measured, torch.full_like(measured, torch.nan))
    term = pose_term(t, measured, position_sigma_m=2e-3, rotation_sigma_rad=1e-2, weight=weights)
    residual = term(objective, spline)
    assert residual.shape == (*batch, 50, 6)
    if weight == "mask":
        assert (residual[~weights] == 0).all() and (residual[weights] != 0).all()
        assert torch.isfinite(term.linearise(objective, spline).d_outputs).all()
    assert_same_systems(objective, spline, term, lambda objective, trajectory: term(objective, trajectory))


def test_pose_term_refuses_a_weight_of_another_shape():
    poses = torch.eye(4, dtype=F64).expand(2, 10, 4, 4)
    t = torch.linspace(0.0, 1.0, 10, dtype=F64)
    with pytest.raises(ShapeError, match=r"weight must have shape \(2, 10\) or \(2, 10, 6\)"):
        pose_term(t, poses, position_sigma_m=1e-3, rotation_sigma_rad=1e-3, weight=torch.ones(10))


@pytest.mark.parametrize(
    "t, match",
    [
        (torch.linspace(0.0, 1.0, 9, dtype=F64), "t_s"),  # one time short
        (torch.linspace(0.0, 1.0, 10, dtype=torch.float32), "float64 seconds or int64 nanoseconds"),
        (torch.linspace(0.0, 1.0, 10, dtype=F64).expand(3, 10), "broadcast"),  # 3 sequences against 2
    ],
    ids=["length", "dtype", "batch"],
)
def test_pose_term_refuses_times_that_do_not_fit_the_poses(t, match):
    poses = torch.eye(4, dtype=F64).expand(2, 10, 4, 4)
    with pytest.raises(ShapeError, match=match):
        pose_term(t, poses, position_sigma_m=1e-3, rotation_sigma_rad=1e-3)


def test_pose_term_broadcasts_batched_poses_over_one_trajectory():
    # As the residual modules do: two measured sequences against one trajectory, (2, M, 6).
    objective, spline, _, _ = imu_problem(())
    t = torch.linspace(*spline.time_range, 10, dtype=F64)
    with torch.no_grad():
        pose = spline.evaluate(t, derivatives=0).pose
    measured = torch.stack([pose, exp_se3(torch.tensor([0.01, 0, 0, 0, 0, 0], dtype=F64)) @ pose])  # 1 cm along world x
    residual = pose_term(t, measured, position_sigma_m=1e-3, rotation_sigma_rad=1e-3)(objective, spline)
    assert residual.shape == (2, 10, 6)
    assert residual[0].abs().max() < 1e-9 and torch.allclose(residual[1, :, 0], torch.full((10,), -10.0, dtype=F64))
