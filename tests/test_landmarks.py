"""Levenberg-Marquardt with landmarks (solvers/landmarks.py): the Schur step, the two-time Jacobians, the contract."""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch
from helpers import reweighted_by_kernel

from torchspline.errors import ShapeError, TorchsplineError
from torchspline.imu import ConstantBias, ImuModel
from torchspline.records import ImuMeasurements
from torchspline.residuals import Huber, ImuResidual, InverseDepthReprojectionResidual, SplineFusionObjective
from torchspline.sim_tracks import tracks_scenario
from torchspline.solvers import _system
from torchspline.solvers._system import _global_parameters
from torchspline.solvers.landmarks import LandmarkTerm, _linearise_landmarks, _System, landmark_levenberg_marquardt
from torchspline.spline import SE3Spline

F64 = torch.float64


def _matrix(system: _System, name: str) -> torch.Tensor:
    """One of the system's parts, the coupling ``h_lx`` and ``h_xx`` dense."""
    if name == "h_lx":
        return system.coupling.to_dense()
    return system.h_xx.to_dense() if name == "h_xx" else getattr(system, name)


@pytest.mark.parametrize("column_sets", [40, 6])
def test_schur_step_is_the_damped_step_of_the_full_system(column_sets):
    # 40 rows with their own columns, or sharing 6 column sets (which add_rows sums in bins).
    generator = torch.Generator().manual_seed(0)
    n, landmarks, rows, d, columns = 12, 5, 40, 2, 4
    system = _System(n, landmarks, F64, torch.device("cpu"))
    jac_x = torch.randn(rows, d, columns, generator=generator, dtype=F64)
    sets = torch.randint(0, n, (column_sets, columns), generator=generator)
    cols = sets[torch.randint(0, column_sets, (rows,), generator=generator)] if column_sets < rows else sets
    cols[:, 0] = cols[:, 1]  # a repeated column adds up
    jac_l = torch.randn(rows, d, generator=generator, dtype=F64)
    landmark = torch.randint(0, landmarks - 1, (rows,), generator=generator)  # the last landmark unseen
    residual = torch.randn(rows, d, generator=generator, dtype=F64)
    key = torch.unique(cols, dim=0, return_inverse=True)[1]
    system.add_rows(jac_x, cols, jac_l, landmark, residual, key)
    system.finish()
    # The full Jacobian, dense: columns x then landmarks.
    full = torch.zeros(rows, d, n + landmarks, dtype=F64)
    for i in range(rows):
        for c in range(columns):
            full[i, :, cols[i, c]] += jac_x[i, :, c]
        full[i, :, n + landmark[i]] += jac_l[i]
    j = full.reshape(rows * d, -1)
    h, g = j.T @ j, j.T @ residual.flatten()
    damping = 1e-2
    scale = torch.where(h.diagonal() > 0, h.diagonal(), torch.ones(n + landmarks, dtype=F64))
    expected = torch.linalg.solve(h + damping * torch.diag(scale), -g)
    step_x, step_l = system.step(damping)
    torch.testing.assert_close(torch.cat([step_x, step_l]), expected, rtol=1e-9, atol=1e-12)
    assert float(step_l[-1]) == 0.0


@pytest.fixture(scope="module")
def problem():
    """A 2 s recording around its true trajectory, perturbed; inverse depths and biases off too."""
    scenario = tracks_scenario(duration_s=2.0, landmarks=150, seed=4)
    truth = scenario.trajectory
    t0, t1 = truth.time_range
    times = torch.linspace(t0, t1, 200, dtype=F64)
    with torch.no_grad():
        poses = truth.evaluate(times, derivatives=0).pose
    from torchspline.fit import fit_pose_spline

    spline, _ = fit_pose_spline(times, poses, 0.1, spline_type=SE3Spline)
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        spline.control_tangent.add_(1e-3 * torch.randn(spline.control_tangent.shape, generator=generator, dtype=F64))
        spline.recenter_()
    start, end = spline.time_range
    rig = scenario.rig
    rig.cam_imu_tangent.requires_grad_(False)
    obs = scenario.observations
    with torch.no_grad():
        t_obs = rig.exposure_time(obs.t_cam_s, obs.pixels[:, 1])
        t_ref = rig.exposure_time(obs.reference_t_cam_s, obs.reference_pixels[:, 1])[obs.landmark]
    inside = (t_obs > start + 0.05) & (t_obs < end - 0.05) & (t_ref > start + 0.05) & (t_ref < end - 0.05)
    tracks = obs.select(inside.nonzero().squeeze(-1))
    imu = scenario.imu_data
    keep = (imu.t_s > start + 0.05) & (imu.t_s < end - 0.05)
    imu = ImuMeasurements(imu.t_s[keep], imu.gyroscope[keep], imu.accelerometer[keep])
    depth = scenario.true_inverse_depth() * (1 + 0.05 * torch.randn(len(obs.reference_t_cam_s), generator=generator, dtype=F64))
    model = ImuModel(
        scenario.imu.noise,
        gyroscope_bias=ConstantBias(torch.zeros(3, dtype=F64)),
        accelerometer_bias=ConstantBias(torch.zeros(3, dtype=F64)),
    )
    model.gravity.tangent.requires_grad_(False)
    residual = InverseDepthReprojectionResidual(rig, depth, sigma_px=0.5)
    objective = SplineFusionObjective(spline, imu=ImuResidual(model), tracks=residual)
    terms = [lambda o, t: torch.cat(o.imu(t, imu)[:2], -1)]

    def track_term(o, reference, t, rows, inverse_depth):
        return o.tracks(t, tracks.select(rows), reference_trajectory=reference, inverse_depth=inverse_depth)

    landmark_terms = [LandmarkTerm(track_term, tracks.landmark, chunk_rows=700)]  # several chunks
    return objective, spline, terms, landmark_terms, residual, tracks, imu


@pytest.mark.grad
def test_linearisation_gradient_matches_autograd(problem):
    objective, spline, terms, landmark_terms, residual, tracks, imu = problem
    objective = copy.deepcopy(objective)
    spline, residual = objective.trajectory, objective.tracks
    globals_ = [(n, p) for n, p in _global_parameters(objective, spline) if p is not residual.inverse_depth]
    assert [n for n, _ in globals_] == ["imu.imu.gyroscope_bias.value", "imu.imu.accelerometer_bias.value", "tracks.rig.timeshift"]
    system = _linearise_landmarks(objective, spline, terms, landmark_terms, globals_, residual.inverse_depth)
    cost = objective(imu=imu, tracks=tracks)
    parameters = [spline.control_tangent, *(p for _, p in globals_), residual.inverse_depth]
    gradients = torch.autograd.grad(cost, parameters)
    expected_x = torch.cat([g.flatten() for g in gradients[:-1]])
    torch.testing.assert_close(system.g_x, 0.5 * expected_x, rtol=1e-6, atol=1e-6 * float(expected_x.abs().max()))
    torch.testing.assert_close(system.g_l, 0.5 * gradients[-1], rtol=1e-6, atol=1e-6 * float(gradients[-1].abs().max()))
    # Gauss-Newton matrix: symmetric, and the landmark diagonal the squared column norms.
    h_xx = _matrix(system, "h_xx")
    torch.testing.assert_close(h_xx, h_xx.T)
    assert bool((h_xx.diagonal() >= 0).all())
    assert bool((system.h_ll >= 0).all())


@pytest.mark.parametrize("line_delay", [None, 0.0], ids=["rolling", "global"])
def test_repeated_query_times_give_the_system_of_one_evaluation_per_row(problem, monkeypatch, line_delay):
    # Each observation's reference, and with a global shutter every row of a frame, queries the
    # trajectory at a time other rows query too; the first pass evaluates each distinct time once.
    objective, spline, terms, landmark_terms, residual, tracks, imu = problem
    objective = copy.deepcopy(objective)
    spline, residual = objective.trajectory, objective.tracks
    if line_delay is not None:
        with torch.no_grad():
            residual.rig.line_delay.fill_(line_delay)
    globals_ = [(n, p) for n, p in _global_parameters(objective, spline) if p is not residual.inverse_depth]
    distinct = _system._distinct_times
    shrunk = []
    monkeypatch.setattr(_system, "_distinct_times", lambda s, t: shrunk.append((len(distinct(s, t)[0]), len(t))) or distinct(s, t))
    once = _linearise_landmarks(objective, spline, terms, landmark_terms, globals_, residual.inverse_depth)
    monkeypatch.setattr(_system, "_distinct_times", lambda s, t: (t, None))
    per_row = _linearise_landmarks(objective, spline, terms, landmark_terms, globals_, residual.inverse_depth)
    # The IMU's 400 times are distinct; per chunk of 700 observations (two chunks) the references have
    # 67 and 36 distinct row times, and with a global shutter the references and the observations
    # 14-25 distinct frame times.
    fewer = [(a, b) for a, b in shrunk if a < b]
    assert len(fewer) >= (len(shrunk) - 1) // 2 and all(a <= 150 for a, _ in fewer)
    if line_delay is not None:
        assert len(fewer) == len(shrunk) - 1 and max(a for a, _ in fewer) <= 30
    for name in ("h_xx", "g_x", "h_ll", "g_l", "h_lx"):
        expected = _matrix(per_row, name)
        torch.testing.assert_close(_matrix(once, name), expected, rtol=1e-12, atol=1e-12 * float(expected.abs().max()))


@pytest.mark.parametrize("kernel", [None, Huber(1.0)], ids=["plain", "huber"])
@pytest.mark.parametrize("calibration", [False, True], ids=["held", "estimated"])
@pytest.mark.parametrize("line_delay", [3e-5, 0.0], ids=["rolling", "global"])
def test_closed_form_track_linearisation_gives_the_forward_mode_system(problem, kernel, calibration, line_delay):
    # InverseDepthReprojectionResidual.linearised through LandmarkTerm.linearise against forward mode
    # through the same residuals: masked rows, a kernel at work, and the camera's extrinsic (its
    # tangent away from zero), time shift and line delay estimated or held.
    objective, spline, terms, landmark_terms, residual, tracks, imu = problem
    objective = copy.deepcopy(objective)
    spline, residual = objective.trajectory, objective.tracks
    residual.kernel = kernel
    rig = residual.rig
    with torch.no_grad():
        rig.line_delay.fill_(line_delay)
        rig.cam_imu_tangent.copy_(torch.tensor([0.01, -0.02, 0.005, 0.02, -0.01, 0.03], dtype=F64))
    rig.cam_imu_tangent.requires_grad_(calibration)
    rig.line_delay.requires_grad_(calibration)
    generator = torch.Generator().manual_seed(3)
    masked = dataclasses.replace(tracks, mask=torch.rand(tracks.t_cam_s.shape, generator=generator) > 0.1)

    def track_term(o, reference, t, rows, depth):
        return o.tracks(t, masked.select(rows), reference_trajectory=reference, inverse_depth=depth)

    def reweighted_term(o, reference, t, rows, depth):
        # The kernel as the closed form linearises it (RobustKernel.linearised; Huber: rho'' <= 0):
        # the unscaled residual weighted by sqrt(rho') at its value, the weight held constant.
        return reweighted_by_kernel(o.tracks, kernel, lambda: track_term(o, reference, t, rows, depth))

    def linearise(o, reference, t, rows, depth):
        return o.tracks.linearised(reference, t, masked.select(rows), depth)

    with torch.no_grad():
        rows = torch.arange(len(masked.landmark))
        found = linearise(objective, spline, spline, rows, residual.inverse_depth[masked.landmark])
    assert found is not None and bool((found.residual[~masked.mask] == 0).all())
    if kernel is not None:
        plain = InverseDepthReprojectionResidual(rig, residual.inverse_depth, sigma_px=residual.sigma_px)(spline, masked)
        assert int((plain.norm(dim=-1) > 1.0).sum()) > 20  # the kernel scales these
    globals_ = [(n, p) for n, p in _global_parameters(objective, spline) if p is not residual.inverse_depth]
    assert len(globals_) == (5 if calibration else 3)
    closed = [LandmarkTerm(track_term, masked.landmark, chunk_rows=700, linearise=linearise)]
    forward = [LandmarkTerm(reweighted_term, masked.landmark, chunk_rows=700)]
    got = _linearise_landmarks(objective, spline, terms, closed, globals_, residual.inverse_depth)
    expected = _linearise_landmarks(objective, spline, terms, forward, globals_, residual.inverse_depth)
    for name in ("h_xx", "g_x", "h_ll", "g_l", "h_lx"):
        want = _matrix(expected, name)
        assert (_matrix(got, name) - want).abs().max() <= 1e-11 * want.abs().max(), name
    # Forward mode through the scaled residuals themselves gives the same gradient: the same minimum.
    exact = _linearise_landmarks(
        objective, spline, terms, [LandmarkTerm(track_term, masked.landmark, chunk_rows=700)], globals_, residual.inverse_depth
    )
    for name in ("g_x", "g_l"):
        want = _matrix(exact, name)
        assert (_matrix(got, name) - want).abs().max() <= 1e-11 * want.abs().max(), name


def test_solver_reaches_the_noise_floor_from_a_perturbed_start(problem):
    objective, spline, terms, landmark_terms, residual, tracks, imu = problem
    objective = copy.deepcopy(objective)
    spline, residual = objective.trajectory, objective.tracks
    landmark_terms = [
        LandmarkTerm(
            lambda o, reference, t, rows, inverse_depth: o.tracks(
                t, tracks.select(rows), reference_trajectory=reference, inverse_depth=inverse_depth
            ),
            tracks.landmark,
        )
    ]
    result = landmark_levenberg_marquardt(objective, spline, terms, landmark_terms, residual.inverse_depth, max_iterations=15)
    assert result.converged, result.reason
    rows = 2 * len(tracks.t_cam_s) + 6 * len(imu.t_s)
    # Measured: 37 x the rows at the start, 1.23 x at the end in 9 iterations (0.5 px noise on the
    # references too, which the residual does not whiten away, and white IMU noise).
    assert result.cost[0] > 20 * rows
    assert result.cost[-1] < 1.3 * rows
    assert all(b <= a for a, b in zip(result.cost, result.cost[1:]))


def test_contract(problem):
    objective, spline, terms, landmark_terms, residual, tracks, imu = problem
    with pytest.raises(ShapeError, match=r"shape \(L,\)"):
        landmark_levenberg_marquardt(objective, spline, terms, landmark_terms, torch.nn.Parameter(torch.zeros(2, 3, dtype=F64)))
    with pytest.raises(ShapeError, match="int64"):
        LandmarkTerm(landmark_terms[0].residual, tracks.landmark.to(torch.int32))
    term = landmark_terms[0].residual
    copied = copy.deepcopy(objective)
    twice = LandmarkTerm(lambda o, a, b, rows, depth: torch.cat([term(o, a, b, rows, depth), term(o, a, b, rows, depth)]), tracks.landmark)
    with pytest.raises(TorchsplineError, match="exactly once"):
        landmark_levenberg_marquardt(copied, copied.trajectory, terms, [twice], copied.tracks.inverse_depth, max_iterations=1)
    doubled = LandmarkTerm(lambda o, a, b, rows, depth: term(o, a, b, rows, depth).repeat(2, 1), tracks.landmark)
    with pytest.raises(TorchsplineError, match="once per row"):
        landmark_levenberg_marquardt(copied, copied.trajectory, terms, [doubled], copied.tracks.inverse_depth, max_iterations=1)

    def linearise_twice(o, a, b, rows, depth):
        o.tracks.linearised(a, b, tracks.select(rows), depth)
        return o.tracks.linearised(a, b, tracks.select(rows), depth)

    closed_twice = LandmarkTerm(term, tracks.landmark, linearise=linearise_twice)
    with pytest.raises(TorchsplineError, match="closed form must evaluate each trajectory exactly once"):
        landmark_levenberg_marquardt(copied, copied.trajectory, terms, [closed_twice], copied.tracks.inverse_depth, max_iterations=1)
    batched = SE3Spline.from_poses(torch.eye(4, dtype=F64).expand(2, 6, 4, 4), 0.1)
    with pytest.raises(ShapeError, match="unbatched"):
        landmark_levenberg_marquardt(objective, batched, terms, landmark_terms, residual.inverse_depth)


def _references_noise_by_forward_mode(objective, term, globals_, columns, jacobian):
    """The references' noise's share of the globals' covariance, (Z^T J^T A)(Z^T J^T A)^T summed per
    landmark: Z the globals' columns ``(N + L, G)`` of H's (pseudo-)inverse, J Z by exact forward mode
    through the track rows along each column, A the rows' derivatives in the references ``(R, d, m)``."""
    spline, residual = objective.trajectory, objective.tracks
    names = {id(p): name for name, p in objective.named_parameters()}
    unknowns = [spline.control_tangent] + [p for _, p in globals_] + [residual.inverse_depth]
    rows = torch.arange(len(term.landmark))

    def rows_at(*values):
        with torch.nn.utils.stateless._reparametrize_module(objective, {names[id(p)]: v for p, v in zip(unknowns, values)}):
            return term.residual(objective, spline, spline, rows, values[-1][term.landmark])

    derivatives = []
    for column in columns.unbind(-1):
        tangents = [part.reshape(p.shape) for part, p in zip(column.split([p.numel() for p in unknowns]), unknowns)]
        derivatives.append(torch.func.jvp(rows_at, tuple(p.detach() for p in unknowns), tuple(tangents))[1])
    rows_z = torch.stack(derivatives, -1)  # J Z, (R, d, G)
    per_landmark = rows_z.new_zeros(residual.inverse_depth.shape[0], jacobian.shape[-1], columns.shape[-1])
    per_landmark.index_add_(0, term.landmark, jacobian.mT @ rows_z)
    return torch.einsum("lmi,lmj->ij", per_landmark, per_landmark)


def test_the_formal_covariance_holds_the_gauge_and_adds_the_references_noise(problem):
    # The globals (the biases, the time shift, the line delay) do not move along the gauge (a
    # translation and a yaw about gravity of the trajectory with its landmarks), so with the gauge held on
    # one control pose their block is the pseudo-inverse's, whose 4 null directions are the gauge.
    from torchspline.fuse import _reference_jacobians
    from torchspline.solvers import landmark_global_covariance

    objective, spline, terms, landmark_terms, residual, tracks, imu = problem
    objective = copy.deepcopy(objective)
    spline, residual = objective.trajectory, objective.tracks
    term = landmark_terms[0]
    result = landmark_levenberg_marquardt(objective, spline, terms, [term], residual.inverse_depth, max_iterations=15)
    assert result.converged, result.reason
    covariance = landmark_global_covariance(objective, spline, terms, [term], residual.inverse_depth)
    globals_ = [(n, p) for n, p in _global_parameters(objective, spline) if p is not residual.inverse_depth]
    assert bool(covariance.ok) and len(globals_) == len(covariance.names) and covariance.matrix.shape[-1] >= 6
    system = _linearise_landmarks(objective, spline, terms, [term], globals_, residual.inverse_depth)
    h_lx = system.coupling.to_dense()
    whole = torch.cat([torch.cat([system.h_xx.to_dense(), h_lx.T], -1), torch.cat([h_lx, torch.diag(system.h_ll)], -1)], -2)
    seen = whole.diagonal() > 0  # knots past the data's ends are unobserved: held, and left out here
    values, vectors = torch.linalg.eigh(whole[seen][:, seen])
    assert bool((values[:4].abs() < 1e-12 * values[-1]).all()) and bool(values[4] > 1e-12 * values[-1])  # the 4-dimensional gauge
    pseudo = whole.new_zeros(whole.shape)
    pseudo[seen.unsqueeze(-1) & seen] = ((vectors[:, 4:] / values[4:]) @ vectors[:, 4:].T).flatten()
    n, g = system.h_xx.shape[0], covariance.matrix.shape[-1]
    expected = pseudo[n - g : n, n - g : n]
    # Relative to the standard deviations: 9.4e-10 (a damping of 1e-9 of the diagonal in place of the
    # held gauge had been 3.5e-3 off, where the data pin a direction down weakly).
    scale = expected.diagonal().sqrt().outer(expected.diagonal().sqrt())
    assert float(((covariance.matrix - expected).abs() / scale).max()) < 1e-7

    # The references' noise, which every observation of a track shares, adds to it (a positive
    # semi-definite matrix, not all zero), and the differences along the inverse's columns leave the
    # parameters where they were.
    def term_for(moved):
        return LandmarkTerm(
            lambda o, reference, t, rows, depth: o.tracks(t, moved.select(rows), reference_trajectory=reference, inverse_depth=depth),
            moved.landmark,
        )

    references = _reference_jacobians(objective, spline, tracks, term_for, residual)
    assert references.shape == (len(tracks.t_cam_s), 2, 2)
    before = [p.detach().clone() for p in objective.parameters()]
    shared = landmark_global_covariance(objective, spline, terms, [term], residual.inverse_depth, reference_jacobians=[references])
    assert all(torch.equal(a, b.detach()) for a, b in zip(before, objective.parameters()))
    extra = torch.linalg.eigvalsh(shared.matrix - covariance.matrix)
    assert bool(extra.min() > -1e-9 * extra.max()) and bool(extra.max() > 0.1 * covariance.matrix.diagonal().min())
    # And it is the sandwich's share, here with the dense pseudo-inverse's columns and forward mode's
    # exact J Z in place of the held gauge and central differences (2.5e-9 of the standard deviations).
    sandwich = _references_noise_by_forward_mode(objective, term, globals_, pseudo[:, n - g : n], references)
    error = (shared.matrix - covariance.matrix - sandwich).abs() / sandwich.diagonal().sqrt().outer(sandwich.diagonal().sqrt())
    assert float(error.max()) < 1e-6
    with pytest.raises(ShapeError, match="one reference Jacobian per landmark term"):
        landmark_global_covariance(objective, spline, terms, [term], residual.inverse_depth, reference_jacobians=[])
    with pytest.raises(ShapeError, match="reference Jacobian of shape"):
        landmark_global_covariance(objective, spline, terms, [term], residual.inverse_depth, reference_jacobians=[references[:5]])


def test_the_rows_differences_at_a_landmark_held_at_infinity_are_one_sided(problem):
    # The solver holds a landmark near infinity at rho = 0, where its residuals are valid and those of
    # rho < 0 are not: a central difference across 0 had read a vanished residual on one side. The
    # one-sided difference there is the derivative of the valid side: the same as a central one taken
    # just inside it, at rho = eps.
    from torchspline.solvers.covariance import _holds, _row_differences

    objective, spline, terms, landmark_terms, residual, tracks, imu = problem
    objective = copy.deepcopy(objective)
    spline, residual = objective.trajectory, objective.tracks
    term = landmark_terms[0]
    landmark_levenberg_marquardt(objective, spline, terms, [term], residual.inverse_depth, max_iterations=15)
    globals_ = [(n, p) for n, p in _global_parameters(objective, spline) if p is not residual.inverse_depth]
    held = int(tracks.landmark[0])
    mine = tracks.landmark == held

    def differences(depth: float) -> torch.Tensor:
        with torch.no_grad():
            residual.inverse_depth[held] = depth
        system = _linearise_landmarks(objective, spline, terms, [term], globals_, residual.inverse_depth)
        columns = system.globals_columns(*_holds(system, (0, 1, 2, 5)))
        unread = system.h_xx.corner.diagonal() <= 0
        return _row_differences(objective, spline, globals_, residual.inverse_depth, term, *columns, unread, 2), columns

    at_zero, columns = differences(0.0)
    g = columns[0].shape[-1]
    reach = float((1e-3 * columns[1][held] / columns[0][-g:].diagonal().sqrt()).abs().max())  # the steps' largest rho move
    inside, _ = differences(100 * reach)
    assert float(residual.inverse_depth.detach()[held]) == 100 * reach  # restored
    scale = float(inside[mine].abs().max())
    # Measured: 2.0e-4 of the rows' scale apart (central differences across 0 had been 9.8e5 of it off).
    assert float((at_zero[mine] - inside[mine]).abs().max()) < 0.01 * scale
