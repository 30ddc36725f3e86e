"""Gradients through the solver: implicit (exact and Gauss-Newton Hessian) and unrolled, against central
finite differences of re-solved problems; batched against one sequence at a time."""

from __future__ import annotations

import copy
import warnings

import pytest
import torch
from torch import nn

from torchspline import ConstantBias, Gravity, ImuModel, ShapeError
from torchspline.fit import fit_pose_spline
from torchspline.lie import log_so3
from torchspline.sim import mocap_scenario
from torchspline.solvers import (
    ImplicitGradientWarning,
    call_with_parameters,
    implicit_parameters,
    levenberg_marquardt,
    unrolled_gauss_newton,
)

pytestmark = pytest.mark.grad
F64 = torch.float64


class Objective(nn.Module):
    def __init__(self, trajectory, imu) -> None:
        super().__init__()
        self.trajectory = trajectory
        self.imu = imu


@pytest.fixture(scope="module")
def problem():
    """A 2 s IMU-against-mocap problem: the spline, the IMU's extrinsic, time shift and biases unknown.

    The inputs: four log-weights (position, rotation, gyroscope, accelerometer) and a shift of the
    gyroscope readings along a fixed direction (a measurement input)."""
    scenario = mocap_scenario(duration_s=2.0, seed=3)
    spline, _ = fit_pose_spline(scenario.t_poses_s, scenario.T_world_body, dt=0.1)
    lo, hi = spline.time_range
    t_imu = scenario.imu_data.t_s
    keep = (t_imu > lo + 0.05) & (t_imu < hi - 0.05)
    data = dict(
        t_poses=scenario.t_poses_s,
        poses=scenario.T_world_body,
        t_imu=t_imu[keep],
        gyroscope=scenario.imu_data.gyroscope[keep],
        accelerometer=scenario.imu_data.accelerometer[keep],
    )
    return scenario, spline, data


def make_objective(problem, batch: int | None = None) -> Objective:
    scenario, spline, _ = problem
    trajectory = copy.deepcopy(spline)
    lead = () if batch is None else (batch,)
    if batch is not None:
        trajectory = type(spline)(spline.reference_poses.expand(batch, -1, -1, -1), spline.dt, spline.t0, spline.order)
    imu = ImuModel(
        scenario.imu.noise,
        gravity=Gravity(scenario.imu.gravity().detach().expand(*lead, 3).clone()),
        gyroscope_bias=ConstantBias(torch.zeros(*lead, 3, dtype=F64)),
        accelerometer_bias=ConstantBias(torch.zeros(*lead, 3, dtype=F64)),
        T_body_imu=torch.eye(4, dtype=F64).expand(*lead, 4, 4).clone(),
        timeshift_spline_imu=torch.zeros(lead, dtype=F64),
        estimate_extrinsic=True,
        estimate_timeshift=True,
    )
    return Objective(trajectory, imu)


GYRO_DIRECTION = torch.tensor([0.3, -0.5, 0.8], dtype=F64)


def terms_for(problem, phi: torch.Tensor):
    """``phi`` ``(..., 5)``: four log-weights and a gyroscope shift (rad/s along GYRO_DIRECTION)."""
    d = problem[2]

    def pose_term(obj, trajectory):
        pose = trajectory.evaluate(d["t_poses"], derivatives=0).pose
        position = (pose[..., :3, 3] - d["poses"][:, :3, 3]) / 5e-4
        rotation = log_so3(d["poses"][:, :3, :3].mT @ pose[..., :3, :3]) / 2e-3
        return torch.cat([position * phi[..., None, 0:1].exp(), rotation * phi[..., None, 1:2].exp()], -1)

    def imu_term(obj, trajectory):
        gyroscope = d["gyroscope"] + phi[..., None, 4:5] * GYRO_DIRECTION.to(phi.dtype)
        r_gyroscope, r_accelerometer = obj.imu.residuals(trajectory, d["t_imu"], gyroscope, d["accelerometer"])
        return torch.cat([r_gyroscope * phi[..., None, 2:3].exp(), r_accelerometer * phi[..., None, 3:4].exp()], -1)

    return [pose_term, imu_term]


def loss(objective, parameters=None):
    """A scalar of everything solved for: positions on the trajectory, biases, time shift, lever arm."""

    def of(obj):
        position = obj.trajectory.evaluate(torch.tensor([0.7, 1.3], dtype=F64), derivatives=0).pose[..., :3, 3]
        imu = obj.imu
        return (
            position.sum()
            + 10 * imu.gyroscope_bias.value.sum()
            + imu.accelerometer_bias.value.sum()
            + 100 * imu.timeshift.sum()
            + imu.T_body_imu()[..., :3, 3].sum()
        )

    return of(objective) if parameters is None else call_with_parameters(objective, parameters, of)


def solved_loss(problem, phi, **kwargs):
    objective = make_objective(problem)
    result = levenberg_marquardt(objective, objective.trajectory, terms_for(problem, phi), max_iterations=60, tolerance=1e-15, **kwargs)
    return objective, result


PHI = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0], dtype=F64)
DIRECTION = torch.tensor([0.6, -0.3, 0.5, 0.4, 0.3], dtype=F64)


def central_difference(problem, h=1e-3):
    """Directional derivative of the re-solved loss along DIRECTION. h = 1e-3: the optimum is known to
    about 1e-8, so smaller steps measure the solver's noise (1e-5 gave a 3% error)."""
    with torch.no_grad():
        plus = loss(solved_loss(problem, PHI + h * DIRECTION)[0])
        minus = loss(solved_loss(problem, PHI - h * DIRECTION)[0])
    return float((plus - minus) / (2 * h))


@pytest.fixture(scope="module")
def finite_difference(problem):
    return central_difference(problem)


@pytest.mark.parametrize("hessian, tolerance", [("exact", 1e-3), ("gauss-newton", 0.1)])
def test_implicit_gradient_matches_central_differences(problem, finite_difference, hessian, tolerance):
    phi = PHI.clone().requires_grad_(True)
    objective, result = solved_loss(problem, phi, differentiable=True, hessian=hessian)
    assert result.converged
    value = loss(objective, result.parameters)
    assert torch.allclose(value, loss(objective))  # the parameters are the solution's values
    (gradient,) = torch.autograd.grad(value, phi)
    analytic = float(gradient @ DIRECTION)
    error = abs(analytic - finite_difference) / abs(finite_difference)
    assert error < tolerance, (analytic, finite_difference)
    if hessian == "exact":
        # Measured 7.5e-5 against 7.0e-2 for the Gauss-Newton Hessian: the second-order terms matter.
        assert error < 2e-4


def test_unrolled_gradient_matches_central_differences(problem):
    def unrolled(phi):
        objective = make_objective(problem)
        result = unrolled_gauss_newton(objective, objective.trajectory, terms_for(problem, phi), iterations=3)
        return objective, result

    phi = PHI.clone().requires_grad_(True)
    objective, result = unrolled(phi)
    assert result.iterations == 3 and result.cost[-1] < 1e-3 * result.cost[0]
    value = loss(objective, result.parameters)
    assert torch.allclose(value, loss(objective))  # the objective holds the last iterate
    (gradient,) = torch.autograd.grad(value, phi)
    h = 1e-4
    with torch.no_grad():
        plus = loss(*(lambda o, r: (o, r.parameters))(*unrolled(PHI + h * DIRECTION)))
        minus = loss(*(lambda o, r: (o, r.parameters))(*unrolled(PHI - h * DIRECTION)))
    fd = float((plus - minus) / (2 * h))
    assert abs(float(gradient @ DIRECTION) - fd) < 1e-6 * abs(fd)  # measured 7.6e-9


def test_unrolled_gradient_reaches_initial_values(problem):
    objective = make_objective(problem)
    start = torch.full((3,), 0.01, dtype=F64, requires_grad=True)
    result = unrolled_gauss_newton(
        objective, objective.trajectory, terms_for(problem, PHI), iterations=1, initial={"imu.gyroscope_bias.value": start}
    )
    (gradient,) = torch.autograd.grad(result.parameters["imu.gyroscope_bias.value"].sum(), start)
    # One Gauss-Newton step on a (nearly) linear bias: the start barely matters, but it is connected,
    # with the derivative of the step's map from the start (a central difference).
    h = 1e-4
    ends = []
    for sign in (1, -1):
        moved = make_objective(problem)
        with torch.no_grad():
            out = unrolled_gauss_newton(
                moved, moved.trajectory, terms_for(problem, PHI), iterations=1, initial={"imu.gyroscope_bias.value": start + sign * h}
            )
        ends.append(out.parameters["imu.gyroscope_bias.value"].sum())
    fd = float((ends[0] - ends[1]) / (2 * h))  # along (1, 1, 1)
    assert 0 < abs(float(gradient.sum())) < 0.5 and abs(float(gradient.sum()) - fd) < 1e-4 * (1 + abs(fd))
    assert result.cost[0] == pytest.approx(float(_cost_at(problem, {"imu.gyroscope_bias.value": start.detach()})))
    with pytest.raises(ShapeError, match="initial values are for globals"):
        unrolled_gauss_newton(objective, objective.trajectory, terms_for(problem, PHI), initial={"nope": start})


def test_batched_implicit_gradients_equal_one_sequence_at_a_time(problem):
    phis = torch.stack([PHI, PHI + 0.2 * DIRECTION]).requires_grad_(True)
    objective = make_objective(problem, batch=2)
    result = levenberg_marquardt(
        objective, objective.trajectory, terms_for(problem, phis), max_iterations=60, tolerance=1e-15, differentiable=True
    )
    weights = torch.tensor([1.0, -2.0], dtype=F64)

    def per_sequence(obj):
        position = obj.trajectory.evaluate(torch.tensor([0.7, 1.3], dtype=F64), derivatives=0).pose[..., :3, 3]
        return position.sum((-1, -2)) + 10 * obj.imu.gyroscope_bias.value.sum(-1)

    (batched,) = torch.autograd.grad((call_with_parameters(objective, result.parameters, per_sequence) * weights).sum(), phis)
    for b in range(2):
        phi = phis[b].detach().clone().requires_grad_(True)
        single, single_result = solved_loss(problem, phi, differentiable=True)
        (gradient,) = torch.autograd.grad(weights[b] * call_with_parameters(single, single_result.parameters, per_sequence), phi)
        assert torch.allclose(batched[b], gradient, rtol=1e-5, atol=1e-9), (b, batched[b], gradient)


def test_unknown_hessian_is_refused(problem):
    objective = make_objective(problem)
    with pytest.raises(ShapeError, match="hessian must be one of"):
        implicit_parameters(objective, objective.trajectory, terms_for(problem, PHI), hessian="newton")
    with pytest.raises(ShapeError, match="hessian must be one of"):  # before any iteration
        levenberg_marquardt(objective, objective.trajectory, terms_for(problem, PHI), hessian="newton", callback=pytest.fail)


def _cost_at(problem, values):
    """The terms' cost of a fresh objective with the globals ``values``."""
    objective = make_objective(problem)
    with torch.no_grad():
        for name, value in values.items():
            objective.get_parameter(name).copy_(value)
        return sum(term(objective, objective.trajectory).square().sum() for term in terms_for(problem, PHI))


def test_the_implicit_gradient_survives_another_solve_of_the_objective(problem, finite_difference):
    # The solution's graph reads a copy of the reference poses: a second solve (which recentres the
    # spline in place) neither breaks the backward pass nor changes call_with_parameters' values.
    phi = PHI.clone().requires_grad_(True)
    objective, result = solved_loss(problem, phi, differentiable=True)
    value = loss(objective, result.parameters)
    levenberg_marquardt(objective, objective.trajectory, terms_for(problem, PHI + 0.3 * DIRECTION), max_iterations=5)
    assert torch.allclose(loss(objective, result.parameters), value, rtol=1e-13, atol=0)
    (gradient,) = torch.autograd.grad(value, phi)
    assert abs(float(gradient @ DIRECTION) - finite_difference) < 2e-4 * abs(finite_difference)


def test_a_global_no_term_reads_has_a_zero_gradient(problem):
    objective = make_objective(problem)
    objective.unused = nn.Parameter(torch.ones(2, dtype=F64))
    phi = PHI.clone().requires_grad_(True)
    result = levenberg_marquardt(objective, objective.trajectory, terms_for(problem, phi), max_iterations=60, differentiable=True)
    (gradient,) = torch.autograd.grad(result.parameters["unused"].sum() + loss(objective, result.parameters), phi, retain_graph=True)
    (without,) = torch.autograd.grad(loss(objective, result.parameters), phi)
    assert torch.allclose(gradient, without, rtol=1e-9, atol=0) and bool(gradient.abs().max() > 0)


def test_the_implicit_gradient_is_first_order_only(problem):
    phi = PHI.clone().requires_grad_(True)
    objective, result = solved_loss(problem, phi, differentiable=True)
    # Refused, not a second derivative that leaves out -H^{-1} v's dependence on the inputs.
    with pytest.raises(RuntimeError, match="first order: differentiate without create_graph"):
        torch.autograd.grad(loss(objective, result.parameters), phi, create_graph=True)


def test_an_unconverged_conjugate_gradient_solve_warns(problem):
    from torchspline.solvers import ImplicitGradientWarning

    phi = PHI.clone().requires_grad_(True)
    objective, _ = solved_loss(problem, phi)
    parameters = implicit_parameters(objective, objective.trajectory, terms_for(problem, phi), max_cg_iterations=1)
    with pytest.warns(ImplicitGradientWarning, match="after 1 iterations at most"):
        torch.autograd.grad(loss(objective, parameters), phi)
    parameters = implicit_parameters(objective, objective.trajectory, terms_for(problem, phi))
    with warnings.catch_warnings():
        warnings.simplefilter("error", ImplicitGradientWarning)
        torch.autograd.grad(loss(objective, parameters), phi)  # converged: no warning


def test_call_with_parameters_refuses_unknown_names(problem):
    objective = make_objective(problem)
    with pytest.raises(ShapeError, match=r"unknown names \['imu.ofset'\]"):
        call_with_parameters(objective, {"imu.ofset": torch.zeros(())}, lambda obj: obj.imu.timeshift)


def test_a_sequence_with_a_non_finite_cost_leaves_the_others_gradients(problem):
    # Sequence 1's weights are NaN: the solver leaves it (initial cost not finite) and its Gauss-Newton
    # matrix does not factorise; sequence 0's gradient is still its own, with a warning about 1, which
    # says where its NaN goes: into what it reads (its own weights here; a shared input would get it too).
    from torchspline.solvers import ImplicitGradientWarning

    phis = torch.stack([PHI, torch.full_like(PHI, torch.nan)]).requires_grad_(True)
    objective = make_objective(problem, batch=2)
    result = levenberg_marquardt(
        objective, objective.trajectory, terms_for(problem, phis), max_iterations=60, tolerance=1e-15, differentiable=True
    )
    assert result.sequences[1].reason == "the initial cost is not finite" and result.sequences[0].converged

    def first(obj):
        return obj.trajectory.evaluate(torch.tensor([0.7, 1.3], dtype=F64), derivatives=0).pose[0, :, :3, 3].sum()

    with pytest.warns(ImplicitGradientWarning, match=r"sequences \[1\] have a non-finite cost gradient.*shares too"):
        (batched,) = torch.autograd.grad(call_with_parameters(objective, result.parameters, first), phis)
    assert not bool(torch.isfinite(batched[1]).any())
    phi = PHI.clone().requires_grad_(True)
    single, single_result = solved_loss(problem, phi, differentiable=True)

    def alone(obj):
        return obj.trajectory.evaluate(torch.tensor([0.7, 1.3], dtype=F64), derivatives=0).pose[:, :3, 3].sum()

    (expected,) = torch.autograd.grad(call_with_parameters(single, single_result.parameters, alone), phi)
    assert torch.allclose(batched[0], expected, rtol=1e-5, atol=1e-9)


def test_the_exact_hessian_is_built_with_the_cameras_second_derivatives(problem, monkeypatch):
    # A fixed camera's fast projection has zero curvature (camera.second_derivatives): the exact
    # Hessian's cost is built inside the context, the Gauss-Newton one needs none.
    import contextlib

    from torchspline.solvers import implicit

    entered = []

    @contextlib.contextmanager
    def spy():
        entered.append(True)
        yield

    monkeypatch.setattr(implicit, "second_derivatives", spy)
    for hessian, count in (("gauss-newton", 0), ("exact", 1)):
        entered.clear()
        objective = make_objective(problem)
        implicit_parameters(objective, objective.trajectory, terms_for(problem, PHI), hessian=hessian)
        assert len(entered) == count, hessian


def _positions_only_fit(dtype, phi, differentiable=True, ridge=None):
    # A spline fitted to positions only (GPS-like): its control-pose rotations are nearly free.
    from torchspline import SE3Spline
    from torchspline.lie import exp_se3

    t = torch.linspace(0.0, 0.6, 40, dtype=torch.float64)
    measured = exp_se3(torch.stack([t, 0.3 * t**2, 0 * t, 0 * t, 0 * t, 0.5 * t], -1)).to(dtype)
    objective = nn.Module()
    objective.trajectory = SE3Spline.from_poses(torch.eye(4, dtype=dtype).repeat(10, 1, 1), dt=0.1)

    def term(o, trajectory):
        return (trajectory.evaluate(t, 0).pose[..., :3, 3] - measured[..., :3, 3] - phi * torch.sin(7 * t).to(dtype)[:, None]) / 0.01

    result = levenberg_marquardt(objective, objective.trajectory, [term], differentiable=differentiable, ridge=ridge)
    queries = torch.tensor([0.25, 0.45], dtype=torch.float64)
    return call_with_parameters(objective, result.parameters, lambda o: o.trajectory.evaluate(queries, 0).pose[..., :3, 3].sum())


def test_float32_implicit_gradients_of_a_weakly_constrained_fit_are_not_zero():
    # In float32 a ridge of 1e-9 of the diagonal is below the precision: the matrix did not factorise and
    # the gradient came out 0.0 (with a warning that blamed a non-finite cost). The default ridge
    # follows the dtype; levenberg_marquardt passes one on.
    from torchspline.solvers.implicit import default_ridge

    assert default_ridge(torch.float64) == 1e-9 and default_ridge(torch.float32) == pytest.approx(1.19e-6, rel=1e-2)
    phi64 = torch.tensor(0.0, dtype=torch.float64, requires_grad=True)
    (exact,) = torch.autograd.grad(_positions_only_fit(torch.float64, phi64), phi64)
    phi32 = torch.tensor(0.0, dtype=torch.float32, requires_grad=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ImplicitGradientWarning)
        (single,) = torch.autograd.grad(_positions_only_fit(torch.float32, phi32), phi32)
    assert abs(float(single) - float(exact)) < 1e-3 * abs(float(exact)) and abs(float(exact)) > 1.0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        (cut,) = torch.autograd.grad(_positions_only_fit(torch.float32, phi32, ridge=1e-9), phi32)
    assert float(cut) == 0.0 and any("a larger ridge" in str(w.message) for w in caught)


def test_unrolled_steps_refuse_a_batch_with_a_non_finite_sequence_naming_it(problem):
    # It raised torch.linalg.LinAlgError (a RuntimeError) for the whole batch, naming no sequence.
    from torchspline.errors import TorchsplineError

    phis = torch.stack([PHI, torch.full_like(PHI, torch.nan)])
    objective = make_objective(problem, batch=2)
    before = objective.trajectory.reference_poses.clone()
    with pytest.raises(TorchsplineError, match=r"at step 1, sequences \[1\] .* no positive definite"):
        unrolled_gauss_newton(objective, objective.trajectory, terms_for(problem, phis), iterations=2)
    assert torch.equal(objective.trajectory.reference_poses, before)


def test_a_sequence_whose_times_leave_its_spline_is_cut_not_the_batch(problem):
    # Sequence 1 asks for poses 5 s past its spline's end: the solver leaves it ("the initial cost is not
    # finite"), and the implicit parameters had raised a TimeRangeError for the whole batch after the
    # solve. Its times are clamped as the solver's are, its gradients zero, sequence 0's its own.
    from torchspline.solvers import ImplicitGradientWarning

    scenario, spline, d = problem
    late = dict(d, t_poses=torch.stack([d["t_poses"], d["t_poses"] + 5.0]))
    phis = torch.stack([PHI, PHI]).requires_grad_(True)
    objective = make_objective(problem, batch=2)
    terms = terms_for((scenario, spline, late), phis)
    result = levenberg_marquardt(objective, objective.trajectory, terms, max_iterations=60, tolerance=1e-15, differentiable=True)
    assert result.sequences[1].reason == "the initial cost is not finite" and result.sequences[0].converged

    def first(obj):
        return obj.trajectory.evaluate(torch.tensor([0.7, 1.3], dtype=F64), derivatives=0).pose[0, :, :3, 3].sum()

    with pytest.warns(ImplicitGradientWarning, match=r"sequences \[1\] have no positive definite.*times outside their spline"):
        (batched,) = torch.autograd.grad(call_with_parameters(objective, result.parameters, first), phis)
    assert bool(batched[1].eq(0).all()) and bool(batched[0].abs().max() > 0)


@pytest.mark.parametrize("hessian", ["exact", "gauss-newton"])
def test_float32_problem_whose_time_shift_is_float64_has_the_float64_gradient(problem, hessian):
    # ImuModel keeps its time shift in float64 (time never in float32), the rest of a float32 problem is
    # float32: the implicit solve had concatenated the globals' incoming gradients into a float64 vector
    # and failed in cholesky_solve ("Expected b and A to have the same dtype"). Measured after the fix:
    # the float32 gradient within 0.7 % of the float64 one in every entry.
    scenario, spline, d = problem

    def gradient(dtype):
        objective = make_objective(problem)
        objective.trajectory = type(spline)(spline.reference_poses.to(dtype), spline.dt, spline.t0, spline.order)
        objective.imu.to(dtype)  # every float tensor, then the time shift back to float64
        objective.imu.timeshift.data = objective.imu.timeshift.data.to(F64)
        assert objective.imu.body_imu_tangent.dtype == dtype and objective.imu.timeshift.dtype == F64
        data = {key: value.to(dtype) if key in ("poses", "gyroscope", "accelerometer") else value for key, value in d.items()}
        phi = PHI.to(dtype).requires_grad_(True)
        terms = terms_for((scenario, spline, data), phi)
        result = levenberg_marquardt(
            objective, objective.trajectory, terms, max_iterations=60, tolerance=1e-15, differentiable=True, hessian=hessian
        )
        (found,) = torch.autograd.grad(loss(objective, result.parameters), phi)
        assert found.dtype == dtype
        return found.to(F64)

    single, double = gradient(torch.float32), gradient(F64)
    assert torch.allclose(single, double, rtol=2e-2, atol=2e-4), (single, double)
