"""Tests of the structured Levenberg-Marquardt solver on spline problems."""

from __future__ import annotations

import pytest
import torch
from test_residuals import NOISE, T_CAM_IMU, TARGET, camera_facing_target, frame_times, make_camera
from torch import nn

from torchspline import CameraRig, ImuModel, ImuResidual, ReprojectionResidual, SE3Spline, SplineFusionObjective
from torchspline.imu import ConstantBias, Gravity
from torchspline.lie import exp_se3, inverse_se3, log_se3
from torchspline.sim import simulate_imu, simulate_target_observations
from torchspline.solvers import levenberg_marquardt

F64 = torch.float64


def calibration_problem(perturb: bool, rolling: bool = True):
    truth = camera_facing_target(seed=11, k=18)
    line_delay = 3e-5 if rolling else 0.0
    truth_rig = CameraRig(make_camera(), T_CAM_IMU, timeshift_cam_imu=0.008, line_delay=line_delay)
    b_g = torch.tensor([0.01, -0.005, 0.003], dtype=F64)
    b_a = torch.tensor([0.05, -0.1, 0.08], dtype=F64)
    gravity = torch.tensor([0.5, -0.3, -9.78], dtype=F64)
    truth_imu = ImuModel(NOISE, gravity=Gravity(gravity), gyroscope_bias=ConstantBias(b_g), accelerometer_bias=ConstantBias(b_a))
    start, end = truth.time_range
    imu_data = simulate_imu(truth, truth_imu, torch.arange(start + 0.03, end - 0.03, 0.005, dtype=F64))
    target = simulate_target_observations(truth, truth_rig, TARGET, frame_times(truth, 24, margin=0.1) - 0.008)
    gen = torch.Generator().manual_seed(3)
    poses = truth.reference_poses
    if perturb:
        poses = exp_se3(0.01 * torch.randn(poses.shape[0], 6, generator=gen, dtype=F64)) @ poses
    spline = SE3Spline.from_poses(poses, dt=truth.dt)
    rig = CameraRig(
        make_camera(),
        exp_se3(torch.tensor([0.01, -0.01, 0.005, 0.02, 0.01, -0.02], dtype=F64)) @ T_CAM_IMU if perturb else T_CAM_IMU,
        timeshift_cam_imu=0.0 if perturb else 0.008,
        line_delay=0.0 if perturb else line_delay,
        estimate_line_delay=rolling,
    )
    tilt = exp_se3(torch.tensor([0, 0, 0, 0.05, -0.04, 0], dtype=F64))[:3, :3] if perturb else torch.eye(3, dtype=F64)
    imu = ImuModel(NOISE, gravity=Gravity(tilt @ gravity))
    if not perturb:
        imu = truth_imu
    objective = SplineFusionObjective(spline, imu=ImuResidual(imu), target=ReprojectionResidual(rig, sigma_px=0.5))
    terms = [
        lambda obj, traj: obj.target(traj, target),
        lambda obj, traj: torch.cat(obj.imu(traj, imu_data)[:2], -1),
    ]
    truth_values = dict(
        T_cam_imu=T_CAM_IMU, timeshift=0.008, line_delay=line_delay, b_g=b_g, b_a=b_a, gravity=gravity, poses=truth.reference_poses
    )
    return objective, spline, rig, imu, terms, truth_values


@pytest.mark.parametrize("rolling", [True, False], ids=["rolling", "global"])
def test_lm_calibrates_from_a_perturbed_start(rolling):
    objective, spline, rig, imu, terms, truth = calibration_problem(perturb=True, rolling=rolling)
    assert rig.is_global_shutter == (not rolling)
    result = levenberg_marquardt(objective, spline, terms, max_iterations=30)
    assert result.converged, result.reason
    assert all(b <= a for a, b in zip(result.cost, result.cost[1:])), "accepted steps never raise the cost"
    assert result.cost[-1] < 1e-8
    error = log_se3(inverse_se3(truth["T_cam_imu"]) @ rig.T_cam_imu().detach())
    assert error.abs().max() < 1e-6
    assert abs(rig.timeshift.item() - truth["timeshift"]) < 1e-7
    assert abs(rig.line_delay.item() - truth["line_delay"]) < 1e-9
    assert torch.allclose(imu.gyroscope_bias.value.detach(), truth["b_g"], atol=1e-7)
    assert torch.allclose(imu.accelerometer_bias.value.detach(), truth["b_a"], atol=1e-5)
    assert torch.allclose(imu.gravity().detach(), truth["gravity"], atol=1e-5)


def test_lm_at_the_truth_stays_there():
    objective, spline, rig, imu, terms, truth = calibration_problem(perturb=False)
    result = levenberg_marquardt(objective, spline, terms, max_iterations=3)
    assert result.cost[0] < 1e-12 and result.cost[-1] <= result.cost[0]
    assert torch.isfinite(spline.reference_poses).all()


def test_lbfgs_on_the_scalar_objective_and_restores_on_failure():
    from torchspline.solvers import minimize_lbfgs

    objective, spline, rig, imu, terms, truth = calibration_problem(perturb=False)
    # LBFGS is not scale-invariant: with the time shift (ms) and line delay (us) free its first step
    # leaves the spline; on the extrinsic alone it converges.
    objective.freeze("trajectory", "imu", "target.rig.timeshift", "target.rig.line_delay")
    with torch.no_grad():
        rig.cam_imu_tangent.add_(torch.tensor([0.002, -0.001, 0.001, 0.002, 0.001, -0.002], dtype=F64))
    data = dict(cost=lambda: sum(term(objective, spline).square().sum() for term in terms))
    result = minimize_lbfgs(data["cost"], objective.parameters(), max_iterations=200)
    assert result.cost[-1] < 1e-6 * result.cost[0], result.reason
    error = log_se3(inverse_se3(truth["T_cam_imu"]) @ rig.T_cam_imu().detach())
    assert error.abs().max() < 1e-5
    # An objective that turns non-finite away from the start leaves the parameters where they were.
    before = rig.cam_imu_tangent.detach().clone()
    bad = minimize_lbfgs(
        lambda: (
            data["cost"]()
            + torch.where(rig.cam_imu_tangent.abs().sum() > before.abs().sum(), float("nan"), 0.0)
            + (rig.cam_imu_tangent - before - 1.0).square().sum()
        ),
        [rig.cam_imu_tangent],
        max_iterations=5,
    )
    assert torch.equal(rig.cam_imu_tangent.detach(), before) and bad.rejected == 1


def test_lbfgs_differentiates_the_parameters_only_and_restores_on_any_error():
    # The closure's backward() had run into everything the objective reads: a network's output (its
    # graph backed through twice, a RuntimeError with x left at a line-search point) and a leaf's .grad
    # (summed over every evaluation, into an outer training step). Any other error left x moved too.
    from torchspline.solvers import minimize_lbfgs

    net = nn.Linear(1, 2).double()
    target = net(torch.ones(1, dtype=F64))
    x = nn.Parameter(torch.zeros(2, dtype=F64))
    result = minimize_lbfgs(lambda: (x - target).square().sum(), [x])
    assert result.converged and torch.allclose(x.detach(), target.detach(), atol=1e-9)
    assert net.weight.grad is None and x.grad is None
    leaf = torch.tensor([1.0, 2.0], dtype=F64, requires_grad=True)
    y = nn.Parameter(torch.zeros(2, dtype=F64))
    assert minimize_lbfgs(lambda: (y - leaf).square().sum(), [y]).converged and leaf.grad is None

    z = nn.Parameter(torch.tensor([3.0, -2.0], dtype=F64))
    calls = []

    def failing() -> torch.Tensor:
        calls.append(1)
        if len(calls) > 2:  # inside the line search
            raise torch.linalg.LinAlgError("not positive definite")
        return (z - 1.0).square().sum()

    with pytest.raises(torch.linalg.LinAlgError):
        minimize_lbfgs(failing, [z])
    assert z.detach().tolist() == [3.0, -2.0]


def test_lbfgs_that_runs_out_of_evaluations_has_not_converged():
    # torch's LBFGS stops after max_iterations * 5 // 4 evaluations as quietly as on a tolerance: 23 of 30
    # iterations on Rosenbrock from (-3, 3), reported as converged with a gradient of 2.4.
    from torchspline.solvers import minimize_lbfgs

    x = torch.nn.Parameter(torch.tensor([-3.0, 3.0], dtype=F64))

    def rosenbrock() -> torch.Tensor:
        return (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2

    short = minimize_lbfgs(rosenbrock, [x], max_iterations=30)
    assert short.iterations < 30 and not short.converged and "max_evaluations = 37" in short.reason
    with torch.no_grad():
        x.copy_(torch.tensor([-3.0, 3.0], dtype=F64))
    long = minimize_lbfgs(rosenbrock, [x], max_iterations=200, max_evaluations=1000)
    assert long.converged and long.cost[-1] < 1e-12 and torch.allclose(x.detach(), torch.ones(2, dtype=F64), atol=1e-6)
    # torch tests the budget before the gradient: a run that stopped on the budget with its gradient
    # within tolerance has converged (the review's trial 2: 8 iterations, gradient 2.0e-6 <= 1e-5).
    torch.manual_seed(0)
    for _trial in range(3):  # the review loop's draws up to its trial 2
        q = torch.randn(3, 3, dtype=F64)
        a, b = q @ q.T + 0.1 * torch.eye(3, dtype=F64), torch.randn(3, dtype=F64)
        torch.randn(3, dtype=F64)
    y = torch.nn.Parameter(torch.randn(3, dtype=F64, generator=torch.Generator().manual_seed(2)))

    def quartic() -> torch.Tensor:
        return 0.5 * y @ a @ y - b @ y + 0.25 * (y**4).sum()

    result = minimize_lbfgs(quartic, [y], max_iterations=100, max_evaluations=10, tolerance_grad=1e-5, tolerance_change=0)
    gradient = torch.autograd.grad(quartic(), y)[0].abs().max().item()
    assert gradient <= 1e-5 and result.converged and "tolerance_grad" in result.reason, (gradient, result.reason)


def test_a_prior_term_that_never_evaluates_the_trajectory():
    # A prior on a global touches the globals only (no trajectory segments). Start the gyroscope bias
    # 0.02 rad/s off with a 1e-6 rad/s prior at the truth: the prior's cost counts and its Jacobian steers.
    objective, spline, rig, imu, terms, truth = calibration_problem(perturb=False)
    with torch.no_grad():
        imu.gyroscope_bias.value.add_(torch.tensor([0.02, 0.0, 0.0], dtype=F64))

    def prior(obj, trajectory):
        return ((obj.imu.imu.gyroscope_bias.value - truth["b_g"]) / 1e-6).unsqueeze(0)

    result = levenberg_marquardt(objective, spline, terms + [prior], max_iterations=20)
    assert result.cost[0] > (0.02 / 1e-6) ** 2
    assert result.cost[-1] < 1e-12  # noise-free data: zero residuals at the truth
    assert torch.allclose(imu.gyroscope_bias.value.detach(), truth["b_g"], atol=1e-9)


@pytest.mark.parametrize("rolling", [True, False], ids=["rolling", "global"])
@pytest.mark.parametrize("spline_type", ["se3", "split"])
def test_two_pass_linearisation_equals_forward_mode(rolling, spline_type):
    # The solver's linearisation (spline outputs' Jacobians in closed form for SE3Spline, by reverse
    # mode for SplitSpline, then forward mode through the terms only) against forward mode through
    # everything (the unrolled path's LocalTrajectory): the same normal equations. Rolling shutter:
    # query times that depend on the time shift and the line delay; global shutter: one query per
    # frame serving all its corners.
    from torchspline import SplitSpline
    from torchspline.solvers._system import _global_parameters, _linearise

    objective, spline, rig, imu, terms, _ = calibration_problem(perturb=True, rolling=rolling)
    if spline_type == "split":
        spline = SplitSpline.from_poses(spline.reference_poses, dt=spline.dt)
        objective = SplineFusionObjective(spline, imu=objective.imu, target=objective.target)
    with torch.no_grad():
        spline.control_tangent.normal_(0.0, 1e-3)  # a state away from the references
    globals_ = _global_parameters(objective, spline)
    with torch.no_grad():
        fast = _linearise(objective, spline, terms, globals_)
        reference = _linearise(objective, spline, terms, globals_, graph=True)
    band, border, corner, grad_b, grad_g, sizes = fast
    assert sizes == reference[5]
    for got, expected in zip((band.band, border, corner, grad_b, grad_g), (reference[0].band, *reference[1:5])):
        assert (got - expected).abs().max() <= 1e-9 * expected.abs().max()


def test_two_pass_linearisation_with_nanosecond_times_and_a_twice_evaluating_term():
    # int64 query times carry no time derivative (nothing can shift them); a term that evaluates the
    # trajectory twice is linearised by forward mode through everything, as before.
    from torch import nn

    from torchspline.solvers._system import _global_parameters, _linearise

    gen = torch.Generator().manual_seed(5)
    poses = exp_se3(0.3 * torch.randn(12, 6, generator=gen, dtype=F64))
    spline = SE3Spline.from_poses(poses, dt=0.1)
    objective = nn.Module()
    objective.trajectory = spline
    objective.offset = nn.Parameter(torch.tensor([0.1, -0.2, 0.3], dtype=F64))
    t_ns = torch.linspace(0, int(0.85e9), 40, dtype=F64).to(torch.int64)
    measured = exp_se3(0.05 * torch.randn(40, 6, generator=gen, dtype=F64)) @ spline.evaluate(t_ns, 0).pose.detach()

    def pose_term(obj, traj):
        out = traj.evaluate(t_ns, 2)
        return torch.cat([out.pose[..., :3, 3] + obj.offset - measured[:, :3, 3], out.acceleration_world * 0.1], -1)

    def twice(obj, traj):
        first, second = traj.evaluate(t_ns, 0), traj.evaluate(t_ns, 1)
        return first.pose[..., :3, 3] - measured[:, :3, 3] + second.velocity_world * obj.offset

    globals_ = _global_parameters(objective, spline)
    with torch.no_grad():
        spline.control_tangent.normal_(0.0, 1e-3, generator=gen)
        for terms in ([pose_term], [twice]):
            fast = _linearise(objective, spline, terms, globals_)
            reference = _linearise(objective, spline, terms, globals_, graph=True)
            for got, expected in zip((fast[0].band, *fast[1:5]), (reference[0].band, *reference[1:5])):
                assert (got - expected).abs().max() <= 1e-10 * expected.abs().max().clamp_min(1.0)


def test_two_pass_linearisation_carries_only_the_outputs_a_term_moves_with(monkeypatch):
    # The second pass carries increments only for the flattened spline outputs the term's residuals
    # have a non-zero derivative in at this point ([e, p, w, v, alpha, a], 18 for derivatives 2): the
    # IMU term never reads the position or the world-frame velocity. A derivative that is zero only at
    # this point (velocity * offset with offset 0) is left out there and carried once it is not; the
    # normal equations equal forward mode through everything either way.
    from torch import nn

    import torchspline.solvers._system as system

    read = []
    original = system._read_outputs
    monkeypatch.setattr(system, "_read_outputs", lambda output, record: read.append(original(output, record)) or read[-1])

    objective, spline, rig, imu, terms, _ = calibration_problem(perturb=True)
    globals_ = system._global_parameters(objective, spline)
    with torch.no_grad():
        system._linearise(objective, spline, terms[1:], globals_)  # the IMU term
    # Rotation, angular velocity, acceleration; not the angular acceleration either: the IMU sits at
    # the body origin (no lever arm), so its derivative is zero here.
    assert [r.tolist() for r in read] == [[0, 1, 2, 6, 7, 8, 15, 16, 17]]

    gen = torch.Generator().manual_seed(7)
    spline = SE3Spline.from_poses(exp_se3(0.3 * torch.randn(12, 6, generator=gen, dtype=F64)), dt=0.1)
    objective = nn.Module()
    objective.trajectory = spline
    objective.offset = nn.Parameter(torch.zeros(3, dtype=F64))
    t = torch.linspace(0.0, 0.85, 40, dtype=F64)

    def term(obj, traj):
        out = traj.evaluate(t, 1)
        return out.pose[..., :3, 3] - 1.0 + out.velocity_world * obj.offset

    globals_ = system._global_parameters(objective, spline)
    with torch.no_grad():
        spline.control_tangent.normal_(0.0, 1e-3, generator=gen)
        for offset, outputs in ((0.0, [3, 4, 5]), (0.5, [3, 4, 5, 9, 10, 11])):
            objective.offset.fill_(offset)
            read.clear()
            fast = system._linearise(objective, spline, [term], globals_)
            reference = system._linearise(objective, spline, [term], globals_, graph=True)
            assert [r.tolist() for r in read] == [outputs]
            for got, expected in zip((fast[0].band, *fast[1:5]), (reference[0].band, *reference[1:5])):
                assert (got - expected).abs().max() <= 1e-10 * expected.abs().max().clamp_min(1.0)


def test_a_float32_spline_solves_with_plain_terms():
    # Float64 times against a float32 spline: the linearisation's replay must keep the spline's dtype
    # (it promoted the outputs to float64, and the rotation product failed on the dtypes).
    t = torch.linspace(0.0, 0.6, 40, dtype=torch.float64)
    solutions = {}
    for dtype in (torch.float32, torch.float64):
        measured = exp_se3(torch.stack([t, 0.3 * t**2, 0 * t, 0 * t, 0 * t, 0.5 * t], -1)).to(dtype)
        objective = nn.Module()
        objective.trajectory = SE3Spline.from_poses(torch.eye(4, dtype=dtype).repeat(10, 1, 1), dt=0.1)

        def term(obj, trajectory, measured=measured):
            pose = trajectory.evaluate(t, derivatives=1).pose
            return (pose[..., :3, 3] - measured[..., :3, 3]) / 0.01

        result = levenberg_marquardt(objective, objective.trajectory, [term])
        assert result.converged and objective.trajectory.reference_poses.dtype == dtype
        with torch.no_grad():
            solutions[dtype] = objective.trajectory.evaluate(t, derivatives=0).pose[..., :3, 3].double()
    assert (solutions[torch.float32] - solutions[torch.float64]).abs().max() < 1e-4


@pytest.mark.parametrize("rolling", [True, False], ids=["rolling", "global"])
def test_global_covariance_is_the_globals_block_of_the_inverse_gauss_newton_matrix(rolling):
    # Against the dense inverse of J^T J over every unknown (control poses and globals), the Jacobian
    # by forward mode through the whole objective: the marginal covariance of the globals.
    from torch.func import functional_call, jacfwd

    from torchspline.solvers import global_covariance

    objective, spline, rig, imu, terms, _ = calibration_problem(perturb=True, rolling=rolling)
    levenberg_marquardt(objective, spline, terms, max_iterations=4)  # a state off the truth, near it
    covariance = global_covariance(objective, spline, terms)
    names = ["trajectory.control_tangent", *covariance.names]
    values = dict(objective.named_parameters())
    flat = torch.cat([values[n].detach().reshape(-1) for n in names])
    sizes = [values[n].numel() for n in names]

    def residuals(x: torch.Tensor) -> torch.Tensor:
        parts = dict(zip(names, (p.reshape(values[n].shape) for p, n in zip(x.split(sizes), names))))
        return torch.cat([functional_call(objective, parts, (term,), {}).reshape(-1) for term in terms])

    def call(term, objective=objective):
        return term(objective, objective.trajectory)

    objective.forward = call  # functional_call runs forward: one term with the parameters swapped in
    jacobian = jacfwd(residuals)(flat)
    dense = torch.linalg.inv(jacobian.mT @ jacobian)[sizes[0] :, sizes[0] :]
    assert bool(covariance.ok)
    assert covariance.matrix.shape == dense.shape
    # Entries relative to their variances' scale (a correlation's units): the dense inverse of this
    # ill-conditioned matrix (variances from 3e-12 to 1.8) carries a few 1e-6 of rounding.
    scale = (dense.diagonal()[:, None] * dense.diagonal()).sqrt()
    assert ((covariance.matrix - dense).abs() / scale).max() < 1e-5
    # Not the corner's own inverse: the control poses are marginalised.
    assert ((torch.linalg.inv(jacobian[:, sizes[0] :].mT @ jacobian[:, sizes[0] :]) - dense).abs() / scale).max() > 0.1
    sigma = covariance.standard_deviation(covariance.names[0])
    assert sigma.shape == values[covariance.names[0]].shape
    assert torch.allclose(sigma.reshape(-1), dense.diagonal()[: sigma.numel()].sqrt(), rtol=1e-5)  # 1.2e-6 measured


def test_global_covariance_of_a_global_no_residual_reads_is_infinite():
    from torchspline.solvers import global_covariance

    objective, spline, rig, imu, terms, _ = calibration_problem(perturb=False, rolling=False)
    objective.unread = nn.Parameter(torch.zeros(2, dtype=F64))
    covariance = global_covariance(objective, spline, terms)
    assert bool(covariance.ok)
    assert torch.isinf(covariance.standard_deviation("unread")).all()
    block = covariance.block("unread")
    others = [n for n in covariance.names if n != "unread"]
    assert torch.isfinite(covariance.block(others[0])).all() and torch.isinf(block.diagonal()).all()
    assert (covariance.block("unread").triu(1) == 0).all()
    assert torch.equal(covariance.block(objective.unread), block) and torch.equal(
        covariance.block(rig.timeshift), covariance.block("target.rig.timeshift")
    )
    with pytest.raises(KeyError):
        covariance.block("nothing")
    with pytest.raises(KeyError, match="a parameter that is none of them"):
        covariance.block(nn.Parameter(torch.zeros(2, dtype=F64)))


def test_pose_standard_deviations_propagate_the_tangent_covariance_to_the_pose():
    # Against the Jacobian of (translation, log(R R0^T)) in the tangent by central differences, at a
    # tangent that is not zero (J_l(tangent) matters) and a translation that is not zero ([p]x matters).
    from torchspline.lie import left_perturb_parts, log_so3
    from torchspline.solvers import pose_standard_deviations

    generator = torch.Generator().manual_seed(4)
    reference = exp_se3(torch.tensor([0.3, -0.2, 0.5, 0.4, -0.3, 0.8], dtype=F64))
    tangent = torch.tensor([0.05, 0.02, -0.04, 0.3, -0.2, 0.25], dtype=F64)
    root = torch.randn(6, 6, generator=generator, dtype=F64) * 1e-3
    block = root @ root.mT

    def pose_of(xi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return left_perturb_parts(xi, reference)

    rotation0, translation0 = pose_of(tangent)
    columns = []
    for i in range(6):
        step = torch.zeros(6, dtype=F64)
        step[i] = 1e-6
        (r_plus, p_plus), (r_minus, p_minus) = pose_of(tangent + step), pose_of(tangent - step)
        columns.append(torch.cat([(p_plus - p_minus), log_so3(r_plus @ rotation0.mT) - log_so3(r_minus @ rotation0.mT)]) / 2e-6)
    jacobian = torch.stack(columns, -1)  # rows: translation, rotation
    expected = (jacobian @ block @ jacobian.mT).diagonal().sqrt()
    rotation, translation = pose_standard_deviations(block, tangent, lie_pose(rotation0, translation0))
    assert torch.allclose(translation, expected[:3], rtol=1e-6) and torch.allclose(rotation, expected[3:], rtol=1e-6)
    # Without the left Jacobian (the tangent taken as the perturbation) it would be visibly off.
    naive = pose_standard_deviations(block, torch.zeros(6, dtype=F64), lie_pose(rotation0, translation0))
    assert not torch.allclose(torch.cat(naive), expected.roll(3), rtol=1e-2)


def lie_pose(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    from torchspline.lie import pose_from_parts

    return pose_from_parts(rotation, translation)


def _spline_against_poses(offset: bool):
    from torchspline.lie import exp_se3

    t = torch.linspace(0.0, 0.6, 40, dtype=F64)
    measured = exp_se3(torch.stack([t, 0.3 * t**2, 0 * t, 0.2 * t, 0 * t, 0.5 * t], -1))
    objective = nn.Module()
    objective.trajectory = SE3Spline.from_poses(torch.eye(4, dtype=F64).repeat(10, 1, 1), dt=0.1)
    if offset:  # a constant position offset, which the spline's translation absorbs: undeterminable
        objective.offset = nn.Parameter(torch.zeros(3, dtype=F64))

    def term(obj, trajectory):
        pose = trajectory.evaluate(t, derivatives=0).pose
        position = pose[..., :3, 3] + (obj.offset if offset else 0.0)
        return torch.cat([(position - measured[..., :3, 3]) / 0.01, (pose[..., :3, :3] - measured[..., :3, :3]).flatten(-2) / 0.01], -1)

    levenberg_marquardt(objective, objective.trajectory, [term])
    return objective, [term]


def test_global_covariance_of_an_undeterminable_global_is_not_ok():
    # The plain inverse of this singular Schur complement had "succeeded" by rounding: ok True, negative
    # variances, and a standard deviation of 0 for the least determined offset.
    from torchspline.solvers import global_covariance

    objective, terms = _spline_against_poses(offset=True)
    covariance = global_covariance(objective, objective.trajectory, terms)
    assert not bool(covariance.ok) and torch.isnan(covariance.standard_deviation("offset")).all()


def test_global_covariance_without_globals_is_empty():
    # It raised a RuntimeError from the C banded solve, which takes no empty columns.
    from torchspline.solvers import global_covariance

    objective, terms = _spline_against_poses(offset=False)
    covariance = global_covariance(objective, objective.trajectory, terms)
    assert bool(covariance.ok) and covariance.matrix.shape == (0, 0) and covariance.names == []


def test_each_sequence_of_a_batch_stops_on_its_own():
    # Sequence 0 starts at its optimum (it stops after one iteration); sequence 1 needs several. Each must
    # end where its own unbatched solve ends, converged: a batch that stopped every sequence once any
    # had converged left sequence 1 at its start.
    from torchspline.lie import exp_se3

    t = torch.linspace(0.0, 0.6, 40, dtype=F64)
    moving = exp_se3(torch.stack([t, 0.3 * t**2, 0 * t, 0.2 * t, 0 * t, 0.5 * t], -1))
    measured = torch.stack([torch.eye(4, dtype=F64).expand(40, 4, 4), moving])  # (2, 40, 4, 4)

    def solve(poses: torch.Tensor):
        objective = nn.Module()
        objective.trajectory = SE3Spline.from_poses(torch.eye(4, dtype=F64).expand(*poses.shape[:-3], 10, 4, 4).clone(), dt=0.1)

        def term(obj, trajectory):
            pose = trajectory.evaluate(t, derivatives=0).pose
            return torch.cat([pose[..., :3, 3] - poses[..., :3, 3], (pose[..., :3, :3] - poses[..., :3, :3]).flatten(-2)], -1) / 0.01

        return objective, levenberg_marquardt(objective, objective.trajectory, [term])

    batched, result = solve(measured)
    alone, single = solve(measured[1])
    assert [s.converged for s in result.sequences] == [True, True], [s.reason for s in result.sequences]
    assert result.sequences[0].iterations == 1 and result.sequences[1].iterations > 2
    assert result.sequences[1].cost[-1] == pytest.approx(single.cost[-1], rel=1e-6, abs=1e-12)
    assert single.cost[-1] < 1e-6 * single.cost[0]
    pose_batched = batched.trajectory.evaluate(t, derivatives=0).pose[1]
    assert torch.allclose(pose_batched, alone.trajectory.evaluate(t, derivatives=0).pose, atol=1e-8)


def test_a_solve_whose_every_step_is_rejected_leaves_the_parameters_alone():
    # Any move of the spline makes the residuals NaN: every step is rejected until the damping is
    # exhausted, and the solver must end where it began ("never to non-finite values or to a higher
    # cost"). Committing the last rejected step's control poses had left the spline at a NaN cost.
    t = torch.linspace(0.0, 0.6, 40, dtype=F64)
    objective = nn.Module()
    objective.trajectory = SE3Spline.from_poses(torch.eye(4, dtype=F64).repeat(10, 1, 1), dt=0.1)
    target = torch.stack([t, 0.5 * t, -t], -1)

    def term(obj, trajectory):
        position = trajectory.evaluate(t, derivatives=0).pose[..., :3, 3]
        moved = bool((obj.trajectory.control_tangent.detach() != 0).any())  # zero where linearised, not in a trial
        return position - target + (float("nan") if moved else 0.0)

    result = levenberg_marquardt(objective, objective.trajectory, [term], max_iterations=3)
    assert "damping exhausted" in result.reason and not result.converged
    assert bool((objective.trajectory.control_tangent == 0).all())
    assert torch.equal(objective.trajectory.reference_poses, torch.eye(4, dtype=F64).repeat(10, 1, 1))
