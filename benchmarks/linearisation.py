"""Where a spline problem's linearisation spends its time, and what the two-pass scheme saves.

(a) The cost per operation of forward-mode autodiff in this torch: 200 elementwise operations on 3000
    float64 values (``out * y + x``), plain, as one ``torch.func.jvp`` in ``x`` (``y`` a constant
    without tangent, as a term's measurements are), the same with ``y`` given a zero tangent,
    forward and backward, and forward with six batched backward passes (one per output of a 6-row
    residual).
(b) The spline outputs' derivatives at 16,000 queries (B = 8 sequences of 2000 IMU samples, cubic
    SE(3), derivatives 2): by reverse mode (one backward pass per output, 18 of them) against
    closed form (``SE3Spline.local_jacobians``); the evaluation alone for scale.
(c) One linearisation of ``calibrate_imu_to_mocap``'s problem (10 s sequences, 100 Hz poses, 200 Hz
    IMU, the first Levenberg-Marquardt iteration's state), B = 1 and 8: the solver's two-pass
    scheme (the pose and IMU terms in closed form, ``ImuModel.linearised_residuals``, and by
    forward mode through the terms) against forward mode through everything (``LocalTrajectory``, what the
    unrolled solver uses); the benchmark checks that they give the same normal equations.
(d) The same linearisation (two-pass) with each term's rows in chunks of 4096, 1024, 512 and 256 per
    sequence (the solver's: 8192 rows of the whole batch on CPU, so 8192 at B = 1 and 1024 at B = 8):
    what a term costs whatever its rows, and what grows with them.
(e) ``CameraModel.project`` (constant parameters) of 4096 points inside a ``jacfwd`` of 31 directions,
    as in a camera term's second pass: the per-point 2x3 Jacobians the library's way (kornia's
    ``dx_`` Jacobians and radtan's in closed form since 2026-12-24; reverse mode from 2026-12-13)
    against forward mode (before 2026-12-12, late).
(f) One linearisation of a camera-IMU calibration's target term (``calibrate_camera_imu``'s Huber
    kernel, EuRoC's radtan cam0): 400 frames of 120 corners on a 20 s trajectory, global and rolling
    shutter, in closed form (``target_term``, ``ReprojectionResidual.linearised``) against forward
    mode through the same residuals (before 2026-12-21, night), weighted as the closed form weighs
    them (``RobustKernel.linearised``: each residual times ``sqrt(rho')`` at its value, held
    constant; :func:`reweighted_forward_term`); the benchmark checks that they give the same normal
    equations. (Forward mode through the Huber-scaled residuals themselves, what the solvers do for a
    term without a closed form, has the same gradient but not the same Gauss-Newton matrix: the
    check failed against it after 2026-12-24's Triggs correction, by up to 1e-2 relative with a
    global shutter and 0.7 with a rolling one.)

Best of 5 after a warm-up. Run: ``python benchmarks/linearisation.py``.
"""

from __future__ import annotations

import torch
from common import best_of, cpu_name

import torchspline.mocap as mocap
import torchspline.solvers.lm as lm
from torchspline import CameraModel, MocapSequence, SE3Spline, calibrate_imu_to_mocap
from torchspline._rowwise import rowwise_jacobian
from torchspline._term_linearisation import ClosedFormTerm
from torchspline.lie import exp_se3
from torchspline.records import TargetObservations
from torchspline.residuals import Huber, ReprojectionResidual, target_term
from torchspline.rig import CameraRig
from torchspline.sim import mocap_scenario
from torchspline.solvers._system import _flatten_evaluation, _global_parameters, _linearise

F64 = torch.float64


def per_operation() -> None:
    x, y = torch.randn(2, 3000, dtype=F64)

    def chain(a: torch.Tensor, b: torch.Tensor = y) -> torch.Tensor:
        out = a
        for _ in range(100):
            out = out * b + a
        return out

    def reverse(outputs: int) -> None:
        a = x.clone().requires_grad_()
        out = chain(a)
        if outputs == 1:
            torch.autograd.grad(out.sum(), a)
        else:
            torch.autograd.grad(out, a, torch.ones(outputs, 3000, dtype=F64), is_grads_batched=True)

    print("(a) 200 elementwise operations on 3000 float64 values")
    print(f"    plain                           {1e3 * best_of(lambda: chain(x)):7.2f} ms")
    print(f"    torch.func.jvp                  {1e3 * best_of(lambda: torch.func.jvp(chain, (x,), (x,))):7.2f} ms")
    zero = torch.zeros_like(y)
    print(f"    the same, y with a zero tangent {1e3 * best_of(lambda: torch.func.jvp(chain, (x, y), (x, zero))):7.2f} ms")
    print(f"    forward + backward              {1e3 * best_of(lambda: reverse(1)):7.2f} ms")
    print(f"    forward + 6 batched backward    {1e3 * best_of(lambda: reverse(6)):7.2f} ms")

    def by_number(a: torch.Tensor, times=lambda t: t * 0.999) -> torch.Tensor:
        for _ in range(200):
            a = times(a)
        return a

    def by_overload(a: torch.Tensor) -> torch.Tensor:
        return by_number(a, lambda t: torch.ops.aten.mul.Scalar(t, 0.999))

    print("    200 products with a Python number, as one torch.func.jvp:")
    print(f"    a * 0.999                       {1e3 * best_of(lambda: torch.func.jvp(by_number, (x,), (x,))):7.2f} ms")
    print(f"    torch.ops.aten.mul.Scalar       {1e3 * best_of(lambda: torch.func.jvp(by_overload, (x,), (x,))):7.2f} ms")


def output_derivatives() -> None:
    gen = torch.Generator().manual_seed(0)
    spline = SE3Spline(exp_se3(0.3 * torch.randn(8, 201, 6, generator=gen, dtype=F64)), 0.05)
    t = torch.rand(8, 2000, generator=gen, dtype=F64) * 9.8
    with torch.no_grad():
        linearisation = spline.relative_linearisation()

    def by_reverse_mode() -> None:
        local = torch.zeros(8, 2000, 4, 6, dtype=F64, requires_grad=True)
        query_t = t.clone().requires_grad_()
        out, _ = spline.evaluate_local(query_t, local, 2, linearisation)
        rowwise_jacobian(_flatten_evaluation(out, 2)[1], [local, query_t])

    with torch.no_grad():
        evaluation = best_of(lambda: spline.evaluate_local(t, torch.zeros(4, 6, dtype=F64), 2, linearisation))
        closed = best_of(lambda: spline.local_jacobians(t, 2, linearisation))
    reverse = best_of(by_reverse_mode)
    print("(b) outputs and derivatives at 16,000 queries (8 x 2000), derivatives 2")
    print(f"    evaluation alone                {1e3 * evaluation:7.1f} ms")
    print(f"    reverse mode (18 backward)      {1e3 * reverse:7.1f} ms")
    print(f"    closed form                     {1e3 * closed:7.1f} ms")


def mocap_problem(batch: int):
    """The arguments of the first linearisation of ``calibrate_imu_to_mocap`` on ``batch`` sequences."""
    scenarios = [mocap_scenario(duration_s=10.0, seed=seed) for seed in range(batch)]
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    captured = {}

    class Captured(Exception):
        pass

    def capture(*args, **kwargs):
        captured["args"] = args
        raise Captured

    original, lm._linearise = lm._linearise, capture
    try:
        calibrate_imu_to_mocap(sequences, scenarios[0].imu.noise)
    except Captured:
        pass
    finally:
        lm._linearise = original
    return captured["args"]


def linearisations() -> None:
    print("(c) one linearisation of the mocap calibration's problem (10 s sequences)")
    for batch in (1, 8):
        objective, spline, terms, globals_ = mocap_problem(batch)
        assert globals_ == _global_parameters(objective, spline)
        with torch.no_grad():
            fast = _linearise(objective, spline, terms, globals_)
            forward = _linearise(objective, spline, terms, globals_, graph=True)
            for got, expected in zip((fast[0].band, *fast[1:5]), (forward[0].band, *forward[1:5])):
                assert (got - expected).abs().max() <= 1e-9 * expected.abs().max()
            plain = [t.residuals if isinstance(t, ClosedFormTerm) else t for t in terms]  # forward mode through every term
            two_pass = best_of(lambda: _linearise(objective, spline, terms, globals_))
            two_pass_forward = best_of(lambda: _linearise(objective, spline, plain, globals_))
            forward_mode = best_of(lambda: _linearise(objective, spline, terms, globals_, graph=True))
        print(
            f"    B = {batch}: forward mode {forward_mode:6.3f} s, two-pass {two_pass_forward:6.3f} s, "
            f"two-pass with the closed-form terms {two_pass:6.3f} s ({forward_mode / two_pass:.1f}x)"
        )


def chunked() -> None:
    print("(d) the two-pass linearisation with each term's rows in chunks")
    default = mocap._CHUNK_ROWS
    for rows in (4096, 1024, 512, 256):
        for batch in (1, 8):
            mocap._CHUNK_ROWS = rows * batch  # on CPU the chunk counts the rows of the whole batch
            objective, spline, terms, globals_ = mocap_problem(batch)
            with torch.no_grad():
                seconds = best_of(lambda: _linearise(objective, spline, terms, globals_))
            print(f"    {rows:4d} rows per chunk, {len(terms):2d} terms, B = {batch}: {1e3 * seconds:6.1f} ms")
    mocap._CHUNK_ROWS = default


def camera_projection() -> None:
    """CameraModel.project with constant parameters inside a jacfwd of 31 directions, as a camera
    term's second pass: its per-point 2x3 Jacobians the library's way against forward mode."""
    print("(e) 4096 points projected inside a jacfwd of 31 directions (per-point Jacobians: the library's / forward mode)")
    euroc, fisheye = [458.654, 457.296, 367.215, 248.375], [190.97, 190.97, 254.93, 256.89]
    models = {
        "none": (euroc, None),
        "radtan": (euroc, [-0.2834, 0.0740, 1.9e-4, 1.8e-5]),
        "equidistant": (fisheye, [0.0034, 0.0007, -0.0020, 0.0002]),
    }
    gen = torch.Generator().manual_seed(0)
    points = 0.3 * torch.randn(4096, 3, generator=gen, dtype=F64)
    points[:, 2] = points[:, 2].abs() + 1.0
    directions = torch.randn(31, 3, generator=gen, dtype=F64)

    def forward_mode(self, points_cam, intrinsics, coeffs):
        base = points_cam.detach()

        def pixels_at(offset):
            out = self._project_safe(base + offset, intrinsics, coeffs)
            return out, out

        jacobian, pixels = torch.func.jacfwd(pixels_at, has_aux=True)(base.new_zeros(3))
        return pixels + (jacobian @ (points_cam - base).unsqueeze(-1)).squeeze(-1)

    library = CameraModel._project_linearised
    for name, (intrinsics, coeffs) in models.items():
        camera = CameraModel(torch.tensor(intrinsics, dtype=F64), name, None if coeffs is None else torch.tensor(coeffs, dtype=F64))

        def run(camera=camera) -> torch.Tensor:
            return torch.func.jacfwd(lambda x: camera.project(points + x @ directions)[0])(torch.zeros(31, dtype=F64))

        times, results = [], []
        for method in (library, forward_mode):
            CameraModel._project_linearised = method
            try:
                with torch.no_grad():
                    results.append(run())
                    times.append(best_of(run))
            finally:
                CameraModel._project_linearised = library
        assert (results[0] - results[1]).abs().max() <= 1e-9 * results[1].abs().max()
        print(f"    {name:12s} {1e3 * times[0]:6.1f} / {1e3 * times[1]:6.1f} ms")


def target_problem(rolling: bool, device: torch.device | str = "cpu", frames: int = 400, corners: int = 120):
    """(f)'s problem: ``(objective, spline, data)``, a camera-IMU calibration's target term (Huber,
    radtan) on a 20 s trajectory, the same numbers on every device."""
    gen = torch.Generator().manual_seed(0)
    spline = SE3Spline.from_poses(exp_se3(0.3 * torch.randn(201, 6, generator=gen, dtype=F64)), dt=0.1)
    camera = CameraModel(
        torch.tensor([458.654, 457.296, 367.215, 248.375], dtype=F64), "radtan", torch.tensor([-0.2834, 0.0740, 1.9e-4, 1.8e-5], dtype=F64)
    )
    start, end = spline.time_range
    t_cam = torch.linspace(start + 0.1, end - 0.2, frames, dtype=F64)
    extrinsic = exp_se3(torch.tensor([0.05, -0.03, 0.02, 0.3, 0.2, -0.1], dtype=F64))
    rig = CameraRig(camera, extrinsic, line_delay=3e-5 if rolling else 0.0, estimate_line_delay=rolling)
    with torch.no_grad():
        world_cam = spline.evaluate(t_cam).pose @ torch.linalg.inv(rig.T_cam_imu())
        across = torch.rand(frames, corners, 2, generator=gen, dtype=F64) - 0.5
        points_cam = torch.cat([across, torch.ones(frames, corners, 1, dtype=F64)], -1)
        points = (world_cam[:, None, :3, :3] @ points_cam.unsqueeze(-1)).squeeze(-1) + world_cam[:, None, :3, 3]
        pixels = camera.project(points_cam)[0] + 2.0 * torch.randn(frames, corners, 2, generator=gen, dtype=F64)
    objective = torch.nn.Module()
    objective.trajectory, objective.target = spline, ReprojectionResidual(rig, kernel=Huber(3.0))
    data = TargetObservations(t_cam.to(device), pixels.to(device), points.to(device))
    return objective.to(device), objective.trajectory, data


def reweighted_forward_term(data: TargetObservations):
    """The target term's residuals for forward mode, with the robust kernel as the closed form
    linearises Huber (``RobustKernel.linearised``, rho'' <= 0): the unscaled residuals times
    ``sqrt(rho')`` at their value, the weight held constant."""

    def term(objective: torch.nn.Module, trajectory: SE3Spline) -> torch.Tensor:
        target = objective.target
        kernel, target.kernel = target.kernel, None
        try:
            plain = target(trajectory, data)
        finally:
            target.kernel = kernel
        return plain * kernel.derivatives(plain.detach().square().sum(-1, keepdim=True))[0].sqrt()

    return term


def target_difference(objective: torch.nn.Module, spline: SE3Spline, data: TargetObservations) -> float:
    """(f)'s check: the largest difference between the closed form's normal equations and forward
    mode's (:func:`reweighted_forward_term`), relative to each matrix's largest entry
    (``tests/test_benchmarks.py`` runs it on a small problem)."""
    globals_ = _global_parameters(objective, spline)
    with torch.no_grad():
        got = _linearise(objective, spline, [target_term(data)], globals_)
        expected = _linearise(objective, spline, [reweighted_forward_term(data)], globals_)
    pairs = zip((got[0].band, *got[1:5]), (expected[0].band, *expected[1:5]))
    return max(float((a - b).abs().max() / b.abs().max()) for a, b in pairs if b.numel())


def target_linearisation() -> None:
    print("(f) one linearisation of a target term, 400 frames x 120 corners (closed form / forward mode)")
    for rolling in (False, True):
        objective, spline, data = target_problem(rolling)
        assert target_difference(objective, spline, data) <= 1e-12
        globals_ = _global_parameters(objective, spline)
        closed, forward = target_term(data), reweighted_forward_term(data)
        with torch.no_grad():
            times = [best_of(lambda term=term: _linearise(objective, spline, [term], globals_)) for term in (closed, forward)]
        shutter = "rolling" if rolling else "global"
        print(f"    {shutter:8s} shutter {1e3 * times[0]:7.1f} / {1e3 * times[1]:7.1f} ms ({times[1] / times[0]:.1f}x)")


if __name__ == "__main__":
    print(f"{cpu_name()}, {torch.get_num_threads()} threads, torch {torch.__version__}")
    per_operation()
    output_derivatives()
    linearisations()
    chunked()
    camera_projection()
    target_linearisation()
