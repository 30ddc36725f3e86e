"""Tests of the IMU model on closed-form trajectories, and of noise, gravity, biases and intrinsics."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import EUROC_IMU_NOISE, random_walk_poses

from torchspline import RdSpline, SE3Spline, SplitSpline
from torchspline.imu import (
    STANDARD_GRAVITY,
    ConstantBias,
    Gravity,
    ImuConfigError,
    ImuIntrinsics,
    ImuModel,
    ImuNoise,
    SplineBias,
)
from torchspline.lie import exp_se3, exp_so3

F64 = torch.float64
NOISE = ImuNoise(**EUROC_IMU_NOISE)


def screw_trajectory(twist: torch.Tensor, start: torch.Tensor, dt: float = 0.1, k: int = 12, cls=SE3Spline):
    """Control poses exp(k dt twist) @ start: a constant-twist motion, which the SE(3) spline
    reproduces exactly (every relative control pose is the same)."""
    steps = torch.arange(k, dtype=F64).unsqueeze(-1) * dt
    return cls.from_poses(exp_se3(steps * twist) @ start, dt=dt)


def interior(spline, count: int = 25) -> torch.Tensor:
    start, end = spline.time_range
    return torch.linspace(start + 0.01, end - 0.01, count, dtype=F64)


def test_resting_imu_reads_plus_g_upward():
    # Identity attitude: the accelerometer's z axis points up and reads +9.81.
    spline = SE3Spline.from_poses(torch.eye(4, dtype=F64).repeat(6, 1, 1), dt=0.1)
    pred = ImuModel(NOISE).predict(spline, interior(spline))
    assert torch.allclose(pred.specific_force_imu, torch.tensor([0.0, 0.0, STANDARD_GRAVITY], dtype=F64).expand_as(pred.specific_force_imu))
    assert torch.all(pred.angular_velocity_imu == 0)
    # Rolled 90 degrees about x, body y points up (R e_y = e_z), so +9.81 appears on y.
    pose = torch.eye(4, dtype=F64)
    pose[:3, :3] = exp_so3(torch.tensor([math.pi / 2, 0, 0], dtype=F64))
    spline = SE3Spline.from_poses(pose.repeat(6, 1, 1), dt=0.1)
    pred = ImuModel(NOISE).predict(spline, interior(spline))
    assert torch.allclose(pred.specific_force_imu[0], torch.tensor([0.0, STANDARD_GRAVITY, 0.0], dtype=F64), atol=1e-12)


@pytest.mark.parametrize("cls", [SE3Spline, SplitSpline])
def test_constant_rotation_rate(cls):
    rate = torch.tensor([0.3, -0.5, 1.1], dtype=F64)
    spline = screw_trajectory(torch.cat([torch.zeros(3, dtype=F64), rate]), torch.eye(4, dtype=F64), cls=cls)
    t = interior(spline)
    pred = ImuModel(NOISE).predict(spline, t)
    # The body rate of R = exp(t [w]x) is w itself; the position never moves.
    assert torch.allclose(pred.angular_velocity_imu, rate.expand_as(pred.angular_velocity_imu), atol=1e-12)
    attitude = spline.evaluate(t, derivatives=0).pose[..., :3, :3]
    up = torch.tensor([0.0, 0.0, STANDARD_GRAVITY], dtype=F64)
    assert torch.allclose(pred.specific_force_imu, (attitude.mT @ up.unsqueeze(-1)).squeeze(-1), atol=1e-10)


def test_circle_at_constant_speed():
    # Body on a circle of radius r about the world z axis, x axis pointing outwards, yaw rate w.
    r, w = 2.0, 0.7
    start = torch.eye(4, dtype=F64)
    start[0, 3] = r
    spline = screw_trajectory(torch.tensor([0, 0, 0, 0, 0, w], dtype=F64), start)
    t = interior(spline)
    out = spline.evaluate(t)
    pred = ImuModel(NOISE).predict(spline, t)
    position = out.pose[..., :3, 3]
    assert torch.allclose(position.norm(dim=-1), torch.full_like(t, r), atol=1e-12)
    assert torch.allclose(out.velocity_world.norm(dim=-1), torch.full_like(t, r * w), atol=1e-12)
    # Centripetal acceleration -w^2 p; specific force in the body frame (-w^2 r, 0, g).
    assert torch.allclose(out.acceleration_world, -(w**2) * position, atol=1e-12)
    expected = torch.tensor([-(w**2) * r, 0.0, STANDARD_GRAVITY], dtype=F64)
    assert torch.allclose(pred.specific_force_imu, expected.expand_as(pred.specific_force_imu), atol=1e-12)
    assert torch.allclose(
        pred.angular_velocity_imu, torch.tensor([0.0, 0.0, w], dtype=F64).expand_as(pred.angular_velocity_imu), atol=1e-12
    )


def test_lever_arm_on_a_spinning_body():
    # Body spins in place at rate w about z; an IMU 0.1 m out along body x feels -w^2 * 0.1 on x.
    w, lever = 1.3, 0.1
    spline = screw_trajectory(torch.tensor([0, 0, 0, 0, 0, w], dtype=F64), torch.eye(4, dtype=F64))
    body_imu = torch.eye(4, dtype=F64)
    body_imu[0, 3] = lever
    pred = ImuModel(NOISE, T_body_imu=body_imu).predict(spline, interior(spline))
    expected = torch.tensor([-(w**2) * lever, 0.0, STANDARD_GRAVITY], dtype=F64)
    assert torch.allclose(pred.specific_force_imu, expected.expand_as(pred.specific_force_imu), atol=1e-12)


@pytest.mark.parametrize("cls", [SE3Spline, SplitSpline])
def test_extrinsic_against_finite_differences_of_the_imu_point(cls):
    spline = cls.from_poses(random_walk_poses(10, step=0.3, seed=3), dt=0.2)
    body_imu = exp_se3(torch.tensor([0.05, -0.1, 0.2, 0.3, -0.2, 0.5], dtype=F64))
    gravity = Gravity(torch.tensor([0.3, -0.2, -9.7], dtype=F64))
    model = ImuModel(NOISE, T_body_imu=body_imu, gravity=gravity)
    t = interior(spline, 15)
    pred = model.predict(spline, t)
    h = 1e-4

    def imu_pose(times):
        return spline.evaluate(times, derivatives=0).pose @ body_imu

    plus, mid, minus = imu_pose(t + h), imu_pose(t), imu_pose(t - h)
    acc_world = (plus[..., :3, 3] - 2 * mid[..., :3, 3] + minus[..., :3, 3]) / h**2
    expected_force = (mid[..., :3, :3].mT @ (acc_world - gravity().detach()).unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(pred.specific_force_imu, expected_force, atol=1e-5 * (1 + expected_force.abs().max().item()))
    from torchspline.lie import log_so3

    h = 1e-6
    w_fd = (log_so3(mid[..., :3, :3].mT @ imu_pose(t + h)[..., :3, :3]) - log_so3(mid[..., :3, :3].mT @ imu_pose(t - h)[..., :3, :3])) / (
        2 * h
    )
    assert torch.allclose(pred.angular_velocity_imu, w_fd, atol=1e-6)


def test_residuals_vanish_at_the_truth_and_are_whitened():
    r, w = 2.0, 0.7
    start = torch.eye(4, dtype=F64)
    start[0, 3] = r
    spline = screw_trajectory(torch.tensor([0, 0, 0, 0, 0, w], dtype=F64), start)
    t = interior(spline)
    b_g = torch.tensor([0.01, -0.02, 0.005], dtype=F64)
    b_a = torch.tensor([0.1, 0.05, -0.2], dtype=F64)
    gyro = torch.tensor([0.0, 0.0, w], dtype=F64) + b_g
    accel = torch.tensor([-(w**2) * r, 0.0, STANDARD_GRAVITY], dtype=F64) + b_a
    gyro, accel = gyro.expand(len(t), 3), accel.expand(len(t), 3)
    model = ImuModel(NOISE, gyroscope_bias=ConstantBias(b_g), accelerometer_bias=ConstantBias(b_a))
    r_gyro, r_accel = model.residuals(spline, t, gyro, accel)
    assert r_gyro.abs().max() < 1e-8 and r_accel.abs().max() < 1e-8
    offset = torch.tensor([1e-3, 0, 0], dtype=F64)
    r_gyro, r_accel = model.residuals(spline, t, gyro + offset, accel + offset)
    assert torch.allclose(r_gyro[:, 0], torch.full_like(t, -1e-3 / (1.7e-4 * math.sqrt(200.0))))
    assert torch.allclose(r_accel[:, 0], torch.full_like(t, -1e-3 / (2.0e-3 * math.sqrt(200.0))))


def test_timeshift_moves_the_clock_and_has_a_gradient():
    spline = SE3Spline.from_poses(random_walk_poses(10, step=0.3, seed=4), dt=0.2)
    t_spline = interior(spline, 20)
    truth = ImuModel(NOISE).predict(spline, t_spline)
    shift = 0.013
    model = ImuModel(NOISE, timeshift_spline_imu=shift, estimate_timeshift=True)
    r_gyro, r_accel = model.residuals(spline, t_spline + shift, truth.angular_velocity_imu.detach(), truth.specific_force_imu.detach())
    assert r_gyro.abs().max() < 1e-8 and r_accel.abs().max() < 1e-8
    assert model.timeshift.requires_grad and not model.body_imu_tangent.requires_grad

    def cost(ts):
        with torch.no_grad():
            model.timeshift.fill_(ts)
        g, a = model.residuals(
            spline, t_spline + shift, truth.angular_velocity_imu.detach() + 0.01, truth.specific_force_imu.detach() + 0.1
        )
        return g.square().sum() + a.square().sum()

    c = cost(shift + 1e-3)
    c.backward()
    analytic = model.timeshift.grad.item()
    h = 1e-7
    numeric = (cost(shift + 1e-3 + h).item() - cost(shift + 1e-3 - h).item()) / (2 * h)
    assert analytic == pytest.approx(numeric, rel=1e-5)


@pytest.mark.grad
def test_gradcheck_imu_residuals():
    spline = SE3Spline.from_poses(random_walk_poses(8, step=0.3, seed=5), dt=0.2)
    t = interior(spline, 6)
    gyro = torch.randn(6, 3, dtype=F64)
    accel = torch.randn(6, 3, dtype=F64)

    def residuals(g_tangent, extrinsic, b_g, b_a, scale):
        model = ImuModel(NOISE, intrinsics=ImuIntrinsics())
        for name, value in (
            ("gravity.tangent", g_tangent),
            ("body_imu_tangent", extrinsic),
            ("gyroscope_bias.value", b_g),
            ("accelerometer_bias.value", b_a),
            ("intrinsics.gyroscope", scale),
        ):
            owner = model
            *path, leaf = name.split(".")
            for part in path:
                owner = getattr(owner, part)
            delattr(owner, leaf)
            setattr(owner, leaf, value)
        return torch.cat(model.residuals(spline, t, gyro, accel), -1)

    inputs = tuple(0.01 * torch.randn(n, dtype=F64).requires_grad_() for n in (2, 6, 3, 3, 9))
    assert torch.autograd.gradcheck(residuals, inputs)


def test_gravity_direction_keeps_its_magnitude():
    g0 = torch.tensor([0.1, 0.2, -9.8], dtype=F64)
    gravity = Gravity(g0)
    assert sum(p.numel() for p in gravity.parameters()) == 2
    with torch.no_grad():
        gravity.tangent.copy_(torch.tensor([0.3, -0.2], dtype=F64))
    assert gravity().norm().item() == pytest.approx(g0.norm().item(), rel=1e-14)
    assert not torch.allclose(gravity(), g0)
    free = Gravity(g0, free=True)
    assert sum(p.numel() for p in free.parameters()) == 3 and torch.equal(free(), g0)
    batched = Gravity(torch.stack([g0, -g0]))
    assert batched().shape == (2, 3) and torch.allclose(batched(), torch.stack([g0, -g0]))
    with pytest.raises(ValueError, match="non-zero"):
        Gravity(torch.zeros(3, dtype=F64))


def test_spline_bias_random_walk_prior_is_the_integral():
    # b(t) = c t has |db/dt|^2 = |c|^2, so the prior is |c|^2 T / sigma^2 exactly.
    c = torch.tensor([0.2, -0.1, 0.05], dtype=F64)
    t = torch.linspace(0, 3, 50, dtype=F64)
    from torchspline.fit import fit_rd_spline

    spline = fit_rd_spline(t, t.unsqueeze(-1) * c, dt=0.5)
    bias = SplineBias(spline)
    duration = spline.time_range[1] - spline.time_range[0]
    sigma = 0.01
    prior = bias.random_walk_residuals(sigma)
    assert prior.shape == (3 * spline.num_segments, 3)
    assert prior.square().sum().item() == pytest.approx(c.square().sum().item() * duration / sigma**2, rel=1e-9)
    assert torch.allclose(bias(t), t.unsqueeze(-1) * c, atol=1e-9)
    assert ConstantBias(c).random_walk_residuals(sigma).shape == (0, 3)


@pytest.mark.parametrize("times", ["shared", "per sequence"])
def test_bias_jacobians_against_autograd(times):
    # Batched biases (2 sequences): the derivative of b(t) in each bias's parameter, autograd's, in
    # the documented layout (..., M, 3, P), the batch the control points' and the times' broadcast.
    gen = torch.Generator().manual_seed(9)
    spline_bias = SplineBias(RdSpline(torch.randn(2, 7, 3, generator=gen, dtype=F64), dt=0.3, t0=-0.1))
    constant_bias = ConstantBias(torch.randn(2, 3, generator=gen, dtype=F64))
    t = torch.linspace(0.0, 1.1, 5, dtype=F64)
    t = t if times == "shared" else torch.stack([t, t.flip(0)])
    for bias in (spline_bias, constant_bias):
        jacobian = bias.jacobian(t)
        size = bias.parameter[0].numel()
        assert jacobian.shape == (2, 5, 3, size)
        for b in range(2):
            full = torch.autograd.functional.jacobian(lambda p: _bias_with(bias, p)(t)[b], bias.parameter.detach())
            # (5, 3, 2, *E): sequence b's rows in its own parameter, none in the other's
            assert torch.allclose(jacobian[b], full.select(2, b).reshape(5, 3, size), rtol=0, atol=1e-14)
            assert (full.select(2, 1 - b) == 0).all()


def _bias_with(bias, parameter):
    """``bias`` with its parameter replaced by ``parameter`` (a graph to it)."""
    if isinstance(bias, ConstantBias):
        copy = ConstantBias(parameter)
        del copy.value
        copy.value = parameter
        return copy
    spline = RdSpline(parameter, dt=bias.spline.dt, t0=bias.spline.t0, order=bias.spline.order)
    del spline.control_points
    spline.control_points = parameter
    return SplineBias(spline)


def test_intrinsics_follow_basalt():
    intrinsics = ImuIntrinsics()
    with torch.no_grad():
        intrinsics.gyroscope.copy_(torch.arange(1.0, 10.0, dtype=F64) / 100)
        intrinsics.accelerometer.copy_(torch.arange(1.0, 7.0, dtype=F64) / 100)
    g = intrinsics.gyroscope_matrix() - torch.eye(3, dtype=F64)
    expected_g = torch.tensor([[0.01, 0.04, 0.07], [0.02, 0.05, 0.08], [0.03, 0.06, 0.09]], dtype=F64)  # column-major
    assert torch.allclose(g, expected_g)
    a = intrinsics.accelerometer_matrix() - torch.eye(3, dtype=F64)
    expected = torch.tensor([[0.01, 0, 0], [0.02, 0.04, 0], [0.03, 0.05, 0.06]], dtype=F64)
    assert torch.allclose(a, expected)
    # A raw measurement made by the scaled sensor, (I + S)^-1 (w + b), leaves no residual.
    spline = screw_trajectory(torch.tensor([0, 0, 0, 0.2, 0.1, 0.5], dtype=F64), torch.eye(4, dtype=F64))
    t = interior(spline, 5)
    model = ImuModel(NOISE, intrinsics=intrinsics)
    pred = model.predict(spline, t)
    raw_g = torch.linalg.solve(intrinsics.gyroscope_matrix(), pred.angular_velocity_imu.mT).mT
    raw_a = torch.linalg.solve(intrinsics.accelerometer_matrix(), pred.specific_force_imu.mT).mT
    r_g, r_a = model.residuals(spline, t, raw_g.detach(), raw_a.detach())
    assert r_g.abs().max() < 1e-9 and r_a.abs().max() < 1e-9


def test_batched_imu_model():
    poses = random_walk_poses(8, seed=6, batch=(2,))
    spline = SE3Spline.from_poses(poses, dt=0.2)
    t = interior(spline, 7)
    gravity = Gravity(torch.tensor([[0.0, 0.0, -9.81], [0.0, 0.5, -9.7]], dtype=F64))
    model = ImuModel(NOISE, gravity=gravity, gyroscope_bias=ConstantBias(torch.zeros(2, 3, dtype=F64)))
    pred = model.predict(spline, t)
    assert pred.specific_force_imu.shape == (2, 7, 3)
    single = ImuModel(NOISE, gravity=Gravity(gravity()[1].detach())).predict(SE3Spline.from_poses(poses[1], dt=0.2), t)
    assert torch.allclose(pred.specific_force_imu[1], single.specific_force_imu, atol=1e-12)


@pytest.mark.parametrize("grad", [True, False], ids=["torch", "native"])
def test_readings_weighted_zero_leave_the_linearisation_finite(grad):
    # linearised_residuals takes masks as row weights: a row weighted zero whose reading was NaN (a
    # dropped sample) stayed NaN (its residual times zero), in the torch code (grad mode) and in the C
    # loop (no_grad). A weight of zero on one sensor's components is enough for that sensor's reading.
    spline = screw_trajectory(torch.tensor([0.3, -0.1, 0.2, 0.5, 0.2, -0.4], dtype=F64), torch.eye(4, dtype=F64))
    model = ImuModel(NOISE, estimate_extrinsic=True)
    t = interior(spline)
    pred = model.predict(spline, t)
    gyroscope, accelerometer = pred.angular_velocity_imu.detach() + 0.01, pred.specific_force_imu.detach() - 0.02
    weight = torch.ones(25, 6, dtype=F64)
    weight[3], weight[7, 3:] = 0.0, 0.0
    dropped_gyroscope, dropped_accelerometer = gyroscope.clone(), accelerometer.clone()
    dropped_gyroscope[3], dropped_accelerometer[3], dropped_accelerometer[7, 1] = float("nan"), float("nan"), float("nan")
    with torch.set_grad_enabled(grad):
        found = model.linearised_residuals(spline, t, dropped_gyroscope, dropped_accelerometer, weight)
        expected = model.linearised_residuals(spline, t, gyroscope, accelerometer, weight)
    assert torch.isfinite(found.residual).all() and (found.residual[3] == 0).all() and (found.residual[7, 3:] == 0).all()
    torch.testing.assert_close(found.residual, expected.residual, rtol=0, atol=0)
    torch.testing.assert_close(found.d_outputs, expected.d_outputs, rtol=0, atol=0)
    assert torch.equal(found.parameters[0][1], expected.parameters[0][1])


def test_an_imu_refuses_an_extrinsic_that_is_not_rigid():
    # A NaN or scaled T_body_imu was taken as it came (NaN residuals, or a lever and rotation that no
    # rigid mounting has).
    body_imu = exp_se3(torch.tensor([0.1, -0.2, 0.05, 0.3, -0.1, 0.2], dtype=F64))
    sheared = body_imu.clone()
    sheared[:3, 1] *= 0.99
    for bad, message in (
        (body_imu * float("nan"), "T_body_imu must have finite entries"),
        (body_imu * 2.0, "T_body_imu must have the last row \\[0, 0, 0, 1\\]"),
        (sheared, "T_body_imu must have a rotation block \\(orthonormal within 1e-06, determinant \\+1\\)"),
        (torch.stack([body_imu, -body_imu]), "last row"),
    ):
        with pytest.raises(ImuConfigError, match=message):
            ImuModel(NOISE, T_body_imu=bad)
    assert torch.equal(ImuModel(NOISE, T_body_imu=body_imu).T_body_imu().detach(), body_imu)


def test_noise_takes_any_real_number_and_keeps_a_float():
    # numpy scalars other than float64 (np.loadtxt's float32, an int64 rate) and 0-d tensors were refused
    # as not "a finite number"; bools, strings and tensors of more dims still are.
    import numpy as np

    values = [np.float32(2.0e-3), np.float64(3.0e-3), torch.tensor(1.7e-4, dtype=F64), np.array(2.0e-5), np.int64(200)]
    noise = ImuNoise(*values)
    assert noise == ImuNoise(float(np.float32(2.0e-3)), 3.0e-3, 1.7e-4, 2.0e-5, 200.0)
    assert all(type(getattr(noise, key)) is float for key in ("accelerometer_noise_density", "gyroscope_noise_density", "update_rate"))
    assert hash(noise) == hash(ImuNoise(float(np.float32(2.0e-3)), 3.0e-3, 1.7e-4, 2.0e-5, 200.0))
    for bad in (True, np.bool_(True), "200", torch.tensor([200.0]), np.array([200.0]), torch.tensor(200.0 + 1.0j), 10**400):
        with pytest.raises(ImuConfigError, match="update_rate must be a finite number \\(an int, float, numpy scalar or 0-d tensor\\)"):
            ImuNoise(2.0e-3, 3.0e-3, 1.7e-4, 2.0e-5, bad)
    with pytest.raises(ImuConfigError, match="update_rate must be positive, got np.int64\\(0\\)"):
        ImuNoise(2.0e-3, 3.0e-3, 1.7e-4, 2.0e-5, np.int64(0))


def test_noise_configuration_errors():
    config = dict(EUROC_IMU_NOISE, rostopic="/imu0")
    assert ImuNoise.from_kalibr(config) == NOISE
    with pytest.raises(ImuConfigError, match="gyroscope_noise_density must be positive, got -0.1"):
        ImuNoise.from_kalibr({**config, "gyroscope_noise_density": -0.1})
    with pytest.raises(ValueError, match="lacks update_rate"):
        ImuNoise.from_kalibr({k: v for k, v in config.items() if k != "update_rate"})
    with pytest.raises(ValueError, match="update_rate must be positive"):
        ImuNoise.from_kalibr({**config, "update_rate": 0})
    with pytest.raises(ValueError, match="accelerometer_random_walk must be a number"):
        ImuNoise.from_kalibr({**config, "accelerometer_random_walk": "fast"})
    with pytest.raises(ValueError, match="finite"):
        ImuNoise.from_kalibr({**config, "accelerometer_random_walk": float("nan")})
    with pytest.raises(ValueError, match="gyroscope_noise_density must be positive, got 0.0"):  # as Kalibr
        ImuNoise.from_kalibr({**config, "gyroscope_noise_density": 0.0})
    with pytest.raises(ValueError, match="update_rate must be a number, got True"):  # YAML 1.1's `yes`
        ImuNoise.from_kalibr({**config, "update_rate": True})


@pytest.mark.parametrize("tangent", [(0.0, 0.0), (1e-9, -2e-9), (0.3, -0.2), (2.0, 1.0)], ids=["zero", "tiny", "moderate", "large"])
def test_gravity_jacobian_matches_forward_mode(tangent):
    # Gravity.jacobian (closed form, SO(3)'s left Jacobian) against torch.func.jacfwd of the gravity in
    # its tangent, small angles (the series branch) and large ones included; a batch of two.
    gravity = Gravity(torch.tensor([[0.5, -0.3, -9.78], [0.0, 0.0, -9.81]], dtype=torch.float64))
    with torch.no_grad():
        gravity.tangent.copy_(torch.tensor([tangent, tangent[::-1]], dtype=torch.float64))
    value = gravity.tangent.detach().clone()

    def at(t):
        return torch.func.functional_call(gravity, {"tangent": t}, ())

    expected = torch.stack([torch.func.jacfwd(at)(value)[b, :, b, :] for b in range(2)])
    assert torch.allclose(gravity.jacobian(), expected, rtol=0, atol=1e-12)
    free = Gravity(torch.tensor([0.5, -0.3, -9.78], dtype=torch.float64), free=True)
    assert torch.equal(free.jacobian(), torch.eye(3, dtype=torch.float64))
