"""Device placement: the pipelines create every tensor on their inputs' device, so that they run on
CUDA as they run on the CPU.

No GPU is needed to check it: the inputs stay on the CPU while torch's default device is ``meta``,
with the C loops and without them (the torch code a CUDA device runs).
A tensor created without an explicit device then lands on ``meta``, and the first operation that mixes
it with an input fails ("Tensor on device meta is not on the expected device cpu"); on a CUDA machine
the same omission would put a CPU tensor beside CUDA inputs.
"""

from __future__ import annotations

import contextlib

import pytest
import torch
from helpers import torch_code_only

from torchspline import ConstantBias, Gravity, ImuIntrinsics, ImuMeasurements, ImuModel, MocapSequence, SplineBias, calibrate_imu_to_mocap
from torchspline.calibration import calibrate_camera_imu
from torchspline.fit import fit_pose_spline, fit_rd_spline
from torchspline.fuse import fuse_tracks
from torchspline.metrics import associate
from torchspline.residuals import pose_term
from torchspline.sim import camera_imu_scenario, mocap_scenario
from torchspline.sim_tracks import tracks_scenario
from torchspline.solvers import ClosedFormTerm, levenberg_marquardt

F64 = torch.float64


@contextlib.contextmanager
def default_device_meta():
    previous = torch.get_default_device()
    torch.set_default_device("meta")
    try:
        yield
    finally:
        torch.set_default_device(previous)


@pytest.fixture(params=["c", "torch"])
def code(request, monkeypatch):
    """The C loops (CPU float64 tensors), or the torch code that runs where they do not apply (on a
    CUDA device): each must create its tensors on the inputs' device."""
    if request.param == "torch":
        torch_code_only(monkeypatch)
    return request.param


def on_cpu(*tensors: torch.Tensor) -> bool:
    return all(t.device.type == "cpu" and bool(torch.isfinite(t).all()) for t in tensors)


def test_the_check_catches_a_tensor_created_without_a_device():
    data = torch.ones(3, dtype=F64)
    with default_device_meta(), pytest.raises(RuntimeError, match="device"):
        data + torch.zeros(3, dtype=F64)
    with default_device_meta():
        assert on_cpu(data + torch.zeros(3, dtype=F64, device=data.device))


@pytest.mark.parametrize("batched", [True, False])
def test_mocap_calibration(batched, code):
    scenarios = [mocap_scenario(duration_s=3.0, seed=seed) for seed in range(2)]
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    with default_device_meta():
        results = calibrate_imu_to_mocap(sequences, scenarios[0].imu.noise, batched=batched, max_iterations=3, noise_rounds=1)
    assert all(on_cpu(r.T_body_imu, r.gyroscope_bias, r.gravity_world) for r in results)


def test_camera_imu_calibration(code):
    s = camera_imu_scenario(duration_s=4.0, rolling_shutter=True)
    with default_device_meta():
        result = calibrate_camera_imu(s.imu_data, s.observations, s.rig.camera, s.imu.noise, rolling_shutter=True, max_iterations=2)
    assert on_cpu(result.T_cam_imu, result.accelerometer_bias)


def test_target_free_fusion(code):
    s = tracks_scenario(duration_s=4.0, seed=0, outlier_fraction=0.05, landmarks=250)
    with default_device_meta():
        fusion = fuse_tracks(s.imu_data, s.observations, s.rig, s.imu.noise, refine_calibration=True, max_iterations=2)
    assert on_cpu(fusion.trajectory.reference_poses, fusion.inverse_depth)


# Three iterations, far from the optimum: conjugate gradients rightly warns; only the devices matter here.
@pytest.mark.filterwarnings("ignore::torchspline.solvers.ImplicitGradientWarning")
def test_implicit_gradient_spline_bias_and_imu_intrinsics():
    """A differentiable solve with a spline bias (its random-walk prior) and IMU intrinsics, then a
    gradient through it: the weight of the gyroscope residuals."""
    s = mocap_scenario(duration_s=2.0, seed=3)
    t_imu = s.imu_data.t_s[(s.imu_data.t_s > 0.1) & (s.imu_data.t_s < 1.9)]
    keep = torch.isin(s.imu_data.t_s, t_imu)
    zeros = torch.zeros(len(t_imu), 3, dtype=F64)
    with default_device_meta():
        spline, _ = fit_pose_spline(s.t_poses_s, s.T_world_body, dt=0.1)
        bias_spline = fit_rd_spline(t_imu, zeros, dt=0.5)
        imu = ImuModel(
            s.imu.noise,
            gravity=Gravity(s.imu.gravity().detach().clone()),
            gyroscope_bias=SplineBias(bias_spline),
            accelerometer_bias=ConstantBias(zeros[0]),
            intrinsics=ImuIntrinsics(device="cpu"),
        )
        assert imu.body_imu_reference.device.type == "cpu"  # the defaults beside the given parts
        objective = torch.nn.Module()
        objective.trajectory, objective.imu = spline, imu
        weight = torch.ones((), dtype=F64, device="cpu", requires_grad=True)

        def imu_term(obj, trajectory):
            r_gyroscope, r_accelerometer = obj.imu.residuals(trajectory, t_imu, s.imu_data.gyroscope[keep], s.imu_data.accelerometer[keep])
            return torch.cat([weight * r_gyroscope, r_accelerometer], -1)

        terms = [imu_term, lambda obj, trajectory: torch.cat(obj.imu.bias_prior_residuals(), -2)]
        result = levenberg_marquardt(objective, spline, terms, max_iterations=3, differentiable=True)
        parameters = result.parameters
        (gradient,) = torch.autograd.grad(parameters["imu.accelerometer_bias.value"].sum(), weight)
    assert on_cpu(gradient)


def test_closed_form_terms_with_a_spline_bias(code):
    """A differentiable solve through the closed-form pose and IMU terms (a spline bias's columns
    through its basis, :meth:`~torchspline.SplineBias.jacobian`), then a gradient through it."""
    s = mocap_scenario(duration_s=2.0, seed=3)
    t_imu = s.imu_data.t_s[(s.imu_data.t_s > 0.1) & (s.imu_data.t_s < 1.9)]
    keep = torch.isin(s.imu_data.t_s, t_imu)
    gyroscope, accelerometer = s.imu_data.gyroscope[keep], s.imu_data.accelerometer[keep]
    zeros = torch.zeros(len(t_imu), 3, dtype=F64)
    with default_device_meta():
        spline, _ = fit_pose_spline(s.t_poses_s, s.T_world_body, dt=0.1)
        imu = ImuModel(
            s.imu.noise,
            gravity=Gravity(s.imu.gravity().detach().clone()),
            gyroscope_bias=ConstantBias(zeros[0]),
            accelerometer_bias=SplineBias(fit_rd_spline(t_imu, zeros, dt=0.5)),
        )
        objective = torch.nn.Module()
        objective.trajectory, objective.imu = spline, imu
        weight = torch.ones((), dtype=F64, device="cpu", requires_grad=True)

        def imu_residuals(obj, trajectory):
            return weight * torch.cat(obj.imu.residuals(trajectory, t_imu, gyroscope, accelerometer), -1)

        def imu_linearisation(obj, trajectory):
            return obj.imu.linearised_residuals(trajectory, t_imu, gyroscope, accelerometer, weight.detach().expand(len(t_imu), 6))

        poses = pose_term(s.t_poses_s, s.T_world_body, position_sigma_m=1e-3, rotation_sigma_rad=1e-3)
        prior = ClosedFormTerm(
            lambda obj, trajectory: obj.imu.accelerometer_bias.random_walk_residuals(1e-3),
            lambda obj, trajectory: obj.imu.accelerometer_bias.random_walk_linearisation(1e-3),
        )
        terms = [poses, ClosedFormTerm(imu_residuals, imu_linearisation), prior]
        result = levenberg_marquardt(objective, spline, terms, max_iterations=3, differentiable=True)
        (gradient,) = torch.autograd.grad(result.parameters["imu.gyroscope_bias.value"].sum(), weight)
    assert on_cpu(gradient)


def test_records_move_to_a_device():
    s = mocap_scenario(duration_s=1.0)
    moved = MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body).to("meta")
    tensors = [moved.imu.t_s, moved.imu.gyroscope, moved.imu.accelerometer, moved.t_poses_s, moved.T_world_body]
    assert isinstance(moved.imu, ImuMeasurements) and all(t.device.type == "meta" for t in tensors)
    assert moved.imu.t_s.dtype == moved.t_poses_s.dtype == F64 and moved.imu.mask is None
    tracks = tracks_scenario(duration_s=1.0, landmarks=50).observations
    assert all(getattr(tracks.to("meta"), name).device.type == "meta" for name in ("t_cam_s", "pixels", "landmark", "reference_pixels"))
    assert tracks.to("meta").landmark.dtype == torch.int64


def test_associate_without_matches():
    with default_device_meta():
        a, b = associate(torch.tensor([1, 2], dtype=torch.int64, device="cpu"), torch.zeros(0, dtype=torch.int64, device="cpu"), 10)
    assert a.device.type == b.device.type == "cpu"
