"""The target reprojection term's closed-form linearisation (``ReprojectionResidual.linearised``,
``CameraRig.linearised_projection``) against forward mode through the same residuals."""

from __future__ import annotations

import pytest
import torch
from helpers import EUROC_CAM0, assert_same_systems, reweighted_by_kernel
from torch import nn

from torchspline import SE3Spline
from torchspline.camera import CameraModel
from torchspline.lie import exp_se3
from torchspline.records import TargetObservations
from torchspline.residuals import Cauchy, Huber, ReprojectionResidual, target_term
from torchspline.rig import CameraRig
from torchspline.solvers._system import _global_parameters, _linearise

F64 = torch.float64
COEFFICIENTS = {"radtan": EUROC_CAM0["coeffs"], "equidistant": [0.01, -0.005, 0.001, -0.0002], "none": None}


def reprojection_problem(rolling: bool, kernel=None, distortion: str = "radtan", estimate_intrinsics: bool = False, row_time="measured"):
    """A spline away from its references, a rig with every parameter away from zero (the extrinsic's
    tangent too), and corners that do not fit (7 sigmas of noise, beyond a Huber threshold of 3),
    one of them behind the camera and a tenth masked out."""
    gen = torch.Generator().manual_seed(0)
    spline = SE3Spline.from_poses(exp_se3(0.3 * torch.randn(14, 6, generator=gen, dtype=F64)), dt=0.1)
    with torch.no_grad():
        spline.control_tangent.normal_(0.0, 1e-2, generator=gen)
    coefficients = COEFFICIENTS[distortion]
    camera = CameraModel(
        torch.tensor(EUROC_CAM0["intrinsics"], dtype=F64),
        distortion_model=distortion,
        distortion_coeffs=None if coefficients is None else torch.tensor(coefficients, dtype=F64),
        resolution=(752, 480),
        estimate_intrinsics=estimate_intrinsics,
    )
    T_cam_imu = exp_se3(torch.tensor([0.05, -0.03, 0.02, 0.3, 0.2, -0.1], dtype=F64))
    rig = CameraRig(camera, T_cam_imu, timeshift_cam_imu=0.004, line_delay=3e-5 if rolling else 0.0, estimate_line_delay=rolling)
    with torch.no_grad():
        rig.cam_imu_tangent.normal_(0.0, 1e-2, generator=gen)
    start, end = spline.time_range
    frames, points = 20, 30
    t_cam = torch.linspace(start + 0.05, end - 0.1, frames, dtype=F64)
    with torch.no_grad():
        world_cam = spline.evaluate(t_cam + 0.004).pose @ torch.linalg.inv(rig.T_cam_imu())
        scale = torch.tensor([2.0, 2.0, 1.0], dtype=F64)
        across = torch.rand(frames, points, 2, generator=gen, dtype=F64) - 0.5
        depth = 1.0 + torch.rand(frames, points, 1, generator=gen, dtype=F64)
        points_cam = torch.cat([across, depth], -1) * scale
        points_cam[0, 0, 2] = -1.0
        points_world = (world_cam[:, None, :3, :3] @ points_cam.unsqueeze(-1)).squeeze(-1) + world_cam[:, None, :3, 3]
        pixels, _ = camera.project(points_cam)
    measured = pixels + 5.0 * torch.randn(pixels.shape, generator=gen, dtype=F64)
    data = TargetObservations(t_cam, measured, points_world, torch.rand(frames, points, generator=gen) > 0.1)
    objective = nn.Module()
    objective.trajectory = spline
    objective.target = ReprojectionResidual(rig, sigma_px=0.7, kernel=kernel, row_time=row_time)
    return objective, spline, rig, data


def forward_only(data):
    return lambda objective, trajectory: objective.target(trajectory, data)


def reweighted(data):
    """Forward mode through the residuals with the kernel as the closed form linearises it
    (``RobustKernel.linearised``, Huber and Cauchy: rho'' <= 0): the unscaled residual weighted by
    sqrt(rho') at its value, the weight held constant."""

    def term(objective, trajectory):
        target = objective.target
        return reweighted_by_kernel(target, target.kernel, lambda: target(trajectory, data))

    return term


@pytest.mark.parametrize("rolling", [False, True], ids=["global", "rolling"])
@pytest.mark.parametrize("kernel", [None, Huber(3.0), Cauchy(2.0)], ids=["plain", "huber", "cauchy"])
@pytest.mark.parametrize("distortion", ["radtan", "equidistant", "none"])
def test_closed_form_reprojection_gives_the_forward_mode_system(rolling, kernel, distortion):
    objective, spline, rig, data = reprojection_problem(rolling, kernel, distortion)
    with torch.no_grad():
        found = objective.target.linearised(spline, data)
    assert found is not None
    assert bool((found.residual[0, 0] == 0).all()) and bool((found.d_outputs[0, 0] == 0).all())  # behind the camera
    if isinstance(kernel, Huber):  # the kernel's scaling is at work
        plain = ReprojectionResidual(rig, sigma_px=0.7)(spline, data)
        assert int((plain.norm(dim=-1) > 3.0).sum()) > 100
    globals_ = {id(p) for _, p in _global_parameters(objective, spline)}
    assert id(rig.timeshift) in globals_ and (id(rig.line_delay) in globals_) == rolling
    assert_same_systems(objective, spline, target_term(data), reweighted(data))
    # and the gradient of forward mode through the scaled residuals themselves: the same minimum.
    globals_ = _global_parameters(objective, spline)
    with torch.no_grad():
        closed = _linearise(objective, spline, [target_term(data)], globals_)
        exact = _linearise(objective, spline, [forward_only(data)], globals_)
    for a, b in zip(closed[3:5], exact[3:5]):  # the control poses' and the globals' gradients
        assert (a - b).abs().max() <= 1e-12 * b.abs().max()
    if kernel is not None:  # the Gauss-Newton matrices differ where the kernel is not quadratic
        assert (closed[0].band - exact[0].band).abs().max() > 1e-6 * exact[0].band.abs().max()


def test_closed_form_reprojection_with_frozen_parameters():
    objective, spline, rig, data = reprojection_problem(True, Huber(3.0))
    rig.cam_imu_tangent.requires_grad_(False)
    rig.timeshift.requires_grad_(False)
    assert len(_global_parameters(objective, spline)) == 1  # the line delay
    assert_same_systems(objective, spline, target_term(data), reweighted(data))


@pytest.mark.parametrize("case", ["estimated intrinsics", "exact row times", "reduction"])
def test_no_closed_form_reprojection_falls_back_to_forward_mode(case):
    objective, spline, rig, data = reprojection_problem(
        True, estimate_intrinsics=case == "estimated intrinsics", row_time="exact" if case == "exact row times" else "measured"
    )
    if case == "reduction":
        objective.target.reduction = "sum"
    with torch.no_grad():
        assert objective.target.linearised(spline, data) is None
    if case != "reduction":  # a reduced term is no solver term
        assert_same_systems(objective, spline, target_term(data), forward_only(data))
