"""Tests of the rolling-shutter rig, the residual modules and the Spline Fusion objective."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import EUROC_CAM0, EUROC_IMU_NOISE

from torchspline import (
    CameraModel,
    CameraRig,
    Cauchy,
    Huber,
    ImuModel,
    ImuNoise,
    ImuResidual,
    InverseDepthReprojectionResidual,
    ReprojectionResidual,
    SE3Spline,
    SplineFusionObjective,
)
from torchspline.errors import TorchsplineError
from torchspline.imu import ConstantBias, Gravity
from torchspline.lie import exp_se3, inverse_se3
from torchspline.records import FeatureTracks, ImuMeasurements, TargetObservations
from torchspline.residuals import RobustKernel, _reference_rays, reduce_residuals
from torchspline.sim import grid_target, simulate_imu, simulate_target_observations

F64 = torch.float64
NOISE = ImuNoise(**EUROC_IMU_NOISE)


def make_camera() -> CameraModel:
    return CameraModel(
        torch.tensor(EUROC_CAM0["intrinsics"], dtype=F64), "radtan", torch.tensor(EUROC_CAM0["coeffs"], dtype=F64), (752, 480)
    )


T_CAM_IMU = exp_se3(torch.tensor([0.02, -0.06, 0.01, 0.02, -0.03, 1.55], dtype=F64))


def camera_facing_target(seed: int = 0, k: int = 14, dt: float = 0.1, batch: tuple[int, ...] = ()) -> SE3Spline:
    """T_world_imu of an IMU whose camera hovers 0.9-1.1 m in front of the target (z = 0 plane),
    looking along world +z, swaying and turning a little."""
    gen = torch.Generator().manual_seed(seed)
    phase = torch.arange(k, dtype=F64) * dt
    cam = torch.zeros(*batch, k, 6, dtype=F64)
    amp = 1.0 + 0.2 * torch.rand(*batch, 1, 6, generator=gen, dtype=F64)
    cam[..., 0] = 0.25 + 0.15 * amp[..., 0] * torch.sin(2.0 * phase)
    cam[..., 1] = 0.25 + 0.1 * amp[..., 1] * torch.cos(1.5 * phase)
    cam[..., 2] = -1.0 + 0.1 * amp[..., 2] * torch.sin(phase)
    cam[..., 3:] = 0.15 * amp[..., 3:] * torch.stack([torch.sin(1.3 * phase), torch.cos(1.1 * phase), torch.sin(0.7 * phase)], -1)
    world_cam = torch.eye(4, dtype=F64).repeat(*batch, k, 1, 1)
    world_cam[..., :3, :3] = exp_se3(torch.cat([torch.zeros_like(cam[..., :3]), cam[..., 3:]], -1))[..., :3, :3]
    world_cam[..., :3, 3] = cam[..., :3]
    return SE3Spline.from_poses(world_cam @ T_CAM_IMU, dt=dt)


def frame_times(spline, count: int, margin: float = 0.05) -> torch.Tensor:
    start, end = spline.time_range
    return torch.linspace(start + margin, end - margin, count, dtype=F64)


TARGET = grid_target(6, 6, 0.1)


def rig_for(line_delay: float = 3.0e-5, timeshift: float = 0.004) -> CameraRig:
    return CameraRig(make_camera(), T_CAM_IMU, timeshift_cam_imu=timeshift, line_delay=line_delay, estimate_line_delay=True)


@pytest.mark.parametrize("row_time", ["measured", "exact"])
def test_reprojection_vanishes_on_noise_free_simulation(row_time):
    spline = camera_facing_target()
    rig = rig_for()
    t_cam = frame_times(spline, 10, margin=0.1)
    data = simulate_target_observations(spline, rig, TARGET, t_cam - 0.004)
    assert data.mask.float().mean() > 0.95, "the target should be in view"
    residual = ReprojectionResidual(rig, row_time=row_time)(spline, data)
    assert residual.shape == (10, 36, 2)
    assert residual.abs().max() < 1e-7


def test_a_rig_refuses_an_extrinsic_that_is_not_rigid():
    # A NaN T_cam_imu made every observation invalid, so the reprojection cost was exactly 0 (a
    # perfect-looking fit); a scaled one was taken as it came.
    camera = make_camera()
    sheared = T_CAM_IMU.clone()
    sheared[0, :3] *= 1.001
    reflected = T_CAM_IMU @ torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=F64))
    batch = torch.stack([T_CAM_IMU, T_CAM_IMU * float("nan")])
    cases = [
        (T_CAM_IMU * float("nan"), "T_cam_imu must have finite entries, got \\[\\[nan"),
        (T_CAM_IMU * 2.0, "T_cam_imu must have the last row \\[0, 0, 0, 1\\], got \\[0.0, 0.0, 0.0, 2.0\\]"),
        (sheared, "orthonormal within 1e-06, determinant \\+1\\), got \\|R\\^T R - I\\| = 0.002"),
        (reflected, "det\\(R\\) = -1"),
        (batch, "finite entries"),
    ]
    for bad, message in cases:
        with pytest.raises(TorchsplineError, match=message):
            CameraRig(camera, bad)
    # Rounding is not refused: float64 to 1e-6, float32 (whose exp reaches 1e-6 from orthonormal) to 7.6e-6.
    nearly = T_CAM_IMU.clone()
    nearly[0, :3] *= 1 + 4e-7
    CameraRig(camera, nearly)
    CameraRig(camera, exp_se3(torch.randn(200, 6, generator=torch.Generator().manual_seed(0)) * 2.0))


def test_kalibr_fields_follow_kalibrs_conventions():
    # Kalibr's camchain: T_cam_imu maps IMU-frame points into the camera frame, and t_imu = t_cam +
    # timeshift_cam_imu (+ line_delay per row). With the IMU resting at the world's origin, the rig's
    # pixels are the camera's of T_cam_imu p, and its exposure times those the fields give.
    rig = CameraRig(make_camera(), T_CAM_IMU, timeshift_cam_imu=0.004, line_delay=2.0e-5)
    fields = rig.kalibr_fields()
    T_cam_imu = torch.tensor(fields["T_cam_imu"], dtype=F64)
    spline = SE3Spline.from_poses(torch.eye(4, dtype=F64).repeat(6, 1, 1), dt=0.1)
    points_imu = torch.tensor([[0.1, -0.05, 1.5], [-0.2, 0.1, 2.0]], dtype=F64)
    assert bool(((T_cam_imu[:3, :3] @ points_imu.T).T[:, 2] + T_cam_imu[2, 3] > 0.5).all())
    t_cam, rows = torch.tensor([0.2, 0.25], dtype=F64), torch.tensor([10.0, 300.0], dtype=F64)
    pixels, valid, t_imu = rig.project(spline, t_cam, points_imu, rows)
    expected, _ = make_camera().project((T_cam_imu[:3, :3] @ points_imu.T).T + T_cam_imu[:3, 3])
    assert bool(valid.all())
    torch.testing.assert_close(pixels, expected, rtol=0, atol=1e-9)
    torch.testing.assert_close(t_imu, t_cam + fields["timeshift_cam_imu"] + fields["line_delay"] * rows, rtol=0, atol=1e-15)
    assert (fields["timeshift_cam_imu"], fields["line_delay"]) == (0.004, 2.0e-5)


def test_zero_line_delay_is_a_global_shutter():
    spline = camera_facing_target(seed=1)
    rig = rig_for(line_delay=0.0)
    t_cam = frame_times(spline, 6, margin=0.1)
    data = simulate_target_observations(spline, rig, TARGET, t_cam)
    # Global shutter by hand: one pose per frame, at t_cam + timeshift.
    world_imu = spline.evaluate(t_cam + 0.004, derivatives=0).pose
    cam_world = T_CAM_IMU @ inverse_se3(world_imu)
    points_cam = (cam_world[:, None, :3, :3] @ TARGET.unsqueeze(-1)).squeeze(-1) + cam_world[:, None, :3, 3]
    expected, _ = make_camera().project(points_cam)
    for row_time in ("measured", "exact"):
        pixels, _, t = rig.project(
            spline, t_cam.repeat_interleave(36), TARGET.repeat(6, 1), data.pixels[..., 1].flatten(), row_time=row_time
        )
        assert torch.allclose(pixels.unflatten(0, (6, 36)), expected, atol=1e-9)
        assert torch.allclose(t, (t_cam + 0.004).repeat_interleave(36))


def test_rolling_shutter_is_visible_in_the_residual():
    spline = camera_facing_target(seed=2)
    t_cam = frame_times(spline, 6, margin=0.1)
    data = simulate_target_observations(spline, rig_for(line_delay=3.0e-5), TARGET, t_cam)
    wrong = ReprojectionResidual(rig_for(line_delay=0.0))(spline, data)
    assert wrong.abs().max() > 0.1, "ignoring a 14 ms readout must cost pixels"


def test_exact_row_time_differs_from_measured_only_through_pixel_noise():
    spline = camera_facing_target(seed=3)
    rig = rig_for(line_delay=5e-5)
    t_cam = frame_times(spline, 5, margin=0.1)
    data = simulate_target_observations(spline, rig, TARGET, t_cam, pixel_noise=2.0, generator=torch.Generator().manual_seed(0))
    flat = dict(t_cam=t_cam.repeat_interleave(36), points_world=TARGET.repeat(5, 1), rows=data.pixels[..., 1].flatten())
    measured, _, t_measured = rig.project(spline, **flat, row_time="measured")
    exact, _, t_exact = rig.project(spline, **flat, row_time="exact")
    # The exact time sits on the predicted row: t = t_cam + timeshift + line_delay * v_hat(t).
    assert torch.allclose(t_exact, flat["t_cam"] + 0.004 + 5e-5 * exact[:, 1].double(), atol=1e-12)
    # 2 px of row noise moves the measured-row time by ~1e-4 s: visible, but far below a pixel.
    difference = (measured - exact).norm(dim=-1)
    assert 1e-4 < difference.max() < 0.2


@pytest.mark.grad
@pytest.mark.parametrize("row_time", ["measured", "exact"])
def test_reprojection_gradients(row_time):
    spline = camera_facing_target(seed=4, k=8)
    rig = rig_for()
    t_cam = frame_times(spline, 2, margin=0.15)
    data = simulate_target_observations(spline, rig, TARGET[::7], t_cam, pixel_noise=0.5, generator=torch.Generator().manual_seed(1))
    residual = ReprojectionResidual(rig, row_time=row_time)
    params = [rig.cam_imu_tangent, rig.timeshift, rig.line_delay, spline.control_tangent]

    def cost():
        return residual(spline, data).square().sum()

    grads = torch.autograd.grad(cost(), params)
    for param, grad in zip(params, grads):
        flat = param.detach().flatten()
        for i in range(0, flat.numel(), max(1, flat.numel() // 6)):
            h = 1e-8 if param is rig.line_delay else 1e-6
            with torch.no_grad():
                param.view(-1)[i] += h
                up = cost().item()
                param.view(-1)[i] -= 2 * h
                down = cost().item()
                param.view(-1)[i] += h
            numeric = (up - down) / (2 * h)
            assert grad.flatten()[i].item() == pytest.approx(numeric, rel=2e-4, abs=1e-6 * (1 + abs(numeric)))


def test_robust_kernels():
    r = torch.tensor([[0.0, 0.0], [0.5, 0.0], [3.0, 4.0]], dtype=F64, requires_grad=True)
    s = r.detach().square().sum(-1)
    huber, cauchy = Huber(1.0), Cauchy(2.0)
    assert torch.allclose(huber.scale(r).square().sum(-1), torch.where(s <= 1, s, 2 * s.sqrt() - 1))
    assert torch.allclose(cauchy.scale(r).square().sum(-1), 4 * torch.log1p(s / 4))
    assert torch.equal(huber.scale(r)[1], r[1].detach()), "Huber leaves small residuals alone"
    cauchy.scale(r).sum().backward()
    assert torch.isfinite(r.grad).all()
    with pytest.raises(ValueError, match="positive"):
        Huber(0.0)


def test_huber_threshold_is_delta_sigmas_not_delta_squared():
    # Huber(delta) is quadratic up to |r| = delta sigmas (s = |r|^2 = delta^2) and linear beyond,
    # rho = 2 delta |r| - delta^2; with delta = 2 (not 1, where delta and delta^2 agree) by hand:
    # |r| = 1.5 and 2 are left alone, |r| = 3 costs 2 * 2 * 3 - 4 = 8, |r| = 5 costs 16.
    huber = Huber(2.0)
    s = torch.tensor([2.25, 4.0, 9.0, 25.0], dtype=F64)
    assert torch.allclose(huber.rho(s), torch.tensor([2.25, 4.0, 8.0, 16.0], dtype=F64), rtol=0, atol=1e-12)
    r = torch.tensor([[1.5, 0.0], [0.0, 3.0]], dtype=F64)
    assert torch.equal(huber.scale(r)[0], r[0])
    assert torch.allclose(huber.scale(r)[1].square().sum(), torch.tensor(8.0, dtype=F64), rtol=0, atol=1e-12)


class _Stiffening(RobustKernel):
    """A kernel with rho'' > 0 (no robust kernel, but the corrector's other branch)."""

    def rho(self, s: torch.Tensor) -> torch.Tensor:
        return s + 0.1 * s * s


@pytest.mark.parametrize("kernel", [Huber(1.0), Cauchy(2.0), _Stiffening()], ids=["huber", "cauchy", "stiffening"])
def test_robust_linearisation_gives_the_gradient_and_the_positive_curvature(kernel):
    # The closed-form terms' kernel linearisation (r~, M), rows r~ and M J: the cost rho(|r|^2)'s
    # gradient 2 rho' J^T r exactly, and its curvature 2 (rho' I + 2 rho'' r r^T) where rho'' > 0,
    # 2 rho' I (reweighted least squares) where rho'' <= 0; zero, quadratic-zone and linear-zone
    # residuals, 2- and 3-vectors; rho' and rho'' against forward mode through rho.
    for d in (2, 3):
        r = torch.cat([torch.zeros(1, d, dtype=F64), 0.1 * torch.ones(1, d, dtype=F64), torch.randn(20, d, dtype=F64) * 3.0])
        s = r.square().sum(-1)
        first = torch.func.vmap(torch.func.grad(kernel.rho))(s)
        second = torch.func.vmap(torch.func.grad(torch.func.grad(kernel.rho)))(s)
        torch.testing.assert_close(torch.stack(kernel.derivatives(s)), torch.stack([first, second]), rtol=1e-12, atol=1e-14)
        scaled, matrix = kernel.linearised(r)
        gradient = torch.func.vmap(torch.func.grad(lambda x: kernel.rho(x.square().sum())))(r)  # 2 rho' r
        torch.testing.assert_close(2 * (matrix.mT @ scaled.unsqueeze(-1)).squeeze(-1), gradient, rtol=1e-12, atol=1e-14)
        eye = torch.eye(d, dtype=F64)
        curvature = first[:, None, None] * eye + 2 * second.clamp_min(0)[:, None, None] * r.unsqueeze(-1) * r.unsqueeze(-2)
        torch.testing.assert_close(matrix.mT @ matrix, curvature, rtol=1e-12, atol=1e-14)
        assert torch.equal(scaled[:2], r[:2]) or isinstance(kernel, (Cauchy, _Stiffening))  # Huber's quadratic zone
    assert bool((second > 0).all()) == isinstance(kernel, _Stiffening)  # both branches are taken


def test_masks_and_reductions():
    r = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], dtype=F64)
    mask = torch.tensor([True, False, True])
    assert torch.equal(reduce_residuals(r, mask, "none")[1], torch.zeros(2, dtype=F64))
    assert reduce_residuals(r, mask, "sum").item() == 1 + 4 + 25 + 36
    assert reduce_residuals(r, mask, "mean").item() == (1 + 4 + 25 + 36) / 2
    with pytest.raises(ValueError, match="reduction"):
        reduce_residuals(r, mask, "max")


@pytest.mark.parametrize("line_delay", [0.0, 3.0e-5], ids=["global", "rolling"])
def test_reprojection_residuals_are_pixels_over_sigma(line_delay):
    # Whitening divides by the standard deviation: measured pixels 0.3 px right of the noise-free
    # image, sigma_px = 0.5, give the residual (predicted - measured) / sigma = (-0.6, 0) everywhere
    # (a shift in u alone moves no rolling-shutter row time), by both the module and its linearisation.
    spline = camera_facing_target(seed=3)
    rig = CameraRig(make_camera(), T_CAM_IMU, timeshift_cam_imu=0.004, line_delay=line_delay)
    data = simulate_target_observations(spline, rig, TARGET, frame_times(spline, 3, margin=0.1))
    shifted = TargetObservations(data.t_cam_s, data.pixels + torch.tensor([0.3, 0.0], dtype=F64), data.points_target, data.mask)
    residual = ReprojectionResidual(rig, sigma_px=0.5)
    expected = torch.tensor([-0.6, 0.0], dtype=F64).expand(data.pixels.shape)
    torch.testing.assert_close(residual(spline, shifted), expected, rtol=0, atol=1e-8)
    with torch.no_grad():
        found = residual.linearised(spline, shifted)
    torch.testing.assert_close(found.residual, expected, rtol=0, atol=1e-8)


def test_masked_and_behind_camera_observations_are_zero():
    spline = camera_facing_target(seed=5)
    rig = rig_for()
    t_cam = frame_times(spline, 3, margin=0.1)
    data = simulate_target_observations(spline, rig, TARGET, t_cam)
    behind = TargetObservations(data.t_cam_s, data.pixels + 5.0, data.points_target.clone(), data.mask.clone())
    behind.points_target[0, :4, 2] = -5.0  # beyond the camera (it sits at z = -1, looking along +z)
    behind.mask[1, :3] = False
    residual = ReprojectionResidual(rig)(spline, behind)
    assert torch.all(residual[0, :4] == 0) and torch.all(residual[1, :3] == 0)
    assert torch.all(residual[2].abs() > 0)
    assert torch.isfinite(residual).all()


@pytest.mark.parametrize("row_time", ["measured", "exact"])
@pytest.mark.parametrize("kernel", [None, Huber(2.0), Cauchy(2.0)], ids=["plain", "huber", "cauchy"])
def test_a_missing_corner_stored_as_nan_gives_finite_gradients(kernel, row_time):
    # A masked-out corner whose pixel and point are NaN: with a robust kernel every gradient was NaN (the
    # mask's zero times the kernel's NaN derivative), and with a rolling shutter its row reached the
    # exposure time (a TimeRangeError at t = nan).
    spline = camera_facing_target(seed=5)
    rig = rig_for()
    data = simulate_target_observations(spline, rig, TARGET, frame_times(spline, 3, margin=0.1))
    mask = data.mask.clone()
    mask[1, 2] = False
    pixels, points = data.pixels.clone(), data.points_target.clone()
    pixels[1, 2], points[1, 2] = float("nan"), float("nan")
    missing = TargetObservations(data.t_cam_s, pixels + 0.5, points, mask)
    kept = TargetObservations(data.t_cam_s, data.pixels + 0.5, data.points_target, mask)
    costs = []
    for observations in (missing, kept):
        spline.control_tangent.grad, rig.timeshift.grad = None, None
        rig.timeshift.requires_grad_(True)
        cost = ReprojectionResidual(rig, kernel=kernel, row_time=row_time, reduction="sum")(spline, observations)
        cost.backward()
        costs.append((cost.item(), spline.control_tangent.grad.clone(), rig.timeshift.grad.clone()))
    assert costs[0][0] == pytest.approx(costs[1][0], rel=1e-12)
    assert torch.isfinite(costs[0][1]).all() and torch.allclose(costs[0][1], costs[1][1], rtol=1e-9, atol=1e-12)
    assert torch.allclose(costs[0][2], costs[1][2], rtol=1e-9)
    linearised = ReprojectionResidual(rig, kernel=kernel).linearised(spline, missing)
    if linearised is not None:
        assert torch.isfinite(linearised.residual).all()


def test_inverse_depth_landmarks():
    spline = camera_facing_target(seed=6)
    rig = rig_for(line_delay=2e-5)
    gen = torch.Generator().manual_seed(2)
    landmarks = torch.rand(12, 3, generator=gen, dtype=F64) * torch.tensor([1.0, 0.8, 2.0], dtype=F64) + torch.tensor(
        [-0.25, -0.15, 0.5], dtype=F64
    )
    t_cam = frame_times(spline, 4, margin=0.1)
    data = simulate_target_observations(spline, rig, landmarks, t_cam)
    assert bool(data.mask.all())
    # Reference observation: frame 0. Its ray at the true inverse depth is the landmark.
    ref_pixels = data.pixels[0]
    t_ref = t_cam[0] + 0.004 + 2e-5 * ref_pixels[:, 1].double()
    world_cam = spline.evaluate(t_ref, derivatives=0).pose @ inverse_se3(T_CAM_IMU)
    depth = (inverse_se3(world_cam)[:, :3, :3] @ landmarks.unsqueeze(-1)).squeeze(-1)[:, 2] + inverse_se3(world_cam)[:, 2, 3]
    tracks = FeatureTracks(
        t_cam_s=t_cam[1:].repeat_interleave(12),
        pixels=data.pixels[1:].flatten(0, 1),
        landmark=torch.arange(12).repeat(3),
        reference_t_cam_s=t_cam[0].repeat(12),
        reference_pixels=ref_pixels,
    )
    residual = InverseDepthReprojectionResidual(rig, 1.0 / depth)
    assert residual(spline, tracks).abs().max() < 1e-6
    # Reference rays per landmark (12 landmarks, 36 observations) or per observation (5 of them): the same.
    few = torch.tensor([0, 13, 26, 31, 35])
    torch.testing.assert_close(residual(spline, tracks.select(few)), residual(spline, tracks)[few], rtol=0, atol=1e-12)
    per_landmark = _reference_rays(rig.camera, tracks)
    torch.testing.assert_close(per_landmark, rig.camera.unproject(ref_pixels[tracks.landmark]), rtol=0, atol=1e-15)
    with torch.no_grad():
        residual.inverse_depth.zero_()  # points at infinity stay finite
    at_infinity = residual(spline, tracks)
    assert torch.isfinite(at_infinity).all() and at_infinity.abs().max() > 1.0
    assert bool(residual.predict(spline, tracks)[1].all())  # at infinity: in front of both cameras
    with torch.no_grad():
        residual.inverse_depth.copy_(-1.0 / depth)  # behind the reference camera, and so behind the other
    pixels, valid = residual.predict(spline, tracks)
    assert not bool(valid.any()) and torch.isfinite(pixels).all()
    # A masked-out observation stored as NaN: zero residual and finite gradients, with a robust kernel too.
    with torch.no_grad():
        residual.inverse_depth.copy_(1.0 / depth)
    nan_pixels = tracks.pixels.clone()
    nan_pixels[3] = float("nan")
    masked = FeatureTracks(
        tracks.t_cam_s, nan_pixels, tracks.landmark, tracks.reference_t_cam_s, tracks.reference_pixels, mask=torch.arange(36) != 3
    )
    robust = InverseDepthReprojectionResidual(rig, 1.0 / depth, kernel=Huber(1.0), reduction="sum")
    robust(spline, masked).backward()
    assert torch.isfinite(spline.control_tangent.grad).all() and torch.isfinite(robust.inverse_depth.grad).all()
    with pytest.raises(TorchsplineError, match="sigma_px must be a positive number of pixels"):
        InverseDepthReprojectionResidual(rig, 1.0 / depth, sigma_px=0.0)
    # A batched rig's extrinsics would broadcast against the observations: no closed form, not wrong rows.
    batched = CameraRig(make_camera(), T_CAM_IMU.expand(36, 4, 4), timeshift_cam_imu=0.004, line_delay=2e-5)
    closed = InverseDepthReprojectionResidual(batched, 1.0 / depth).linearised(spline, spline, tracks, 1.0 / depth[tracks.landmark])
    assert closed is None


def test_objective_recovers_extrinsic_timeshift_and_biases():
    spline = camera_facing_target(seed=7, k=16)
    truth_rig = rig_for(line_delay=3e-5, timeshift=0.006)
    b_g = torch.tensor([0.01, -0.005, 0.003], dtype=F64)
    b_a = torch.tensor([0.05, -0.1, 0.08], dtype=F64)
    gravity = torch.tensor([0.0, 0.0, -9.81], dtype=F64)
    truth_imu = ImuModel(NOISE, gravity=Gravity(gravity), gyroscope_bias=ConstantBias(b_g), accelerometer_bias=ConstantBias(b_a))
    start, end = spline.time_range
    imu_data = simulate_imu(spline, truth_imu, torch.arange(start + 0.02, end - 0.02, 0.005, dtype=F64))
    target = simulate_target_observations(spline, truth_rig, TARGET, frame_times(spline, 20, margin=0.1) - 0.006)
    # Start from a perturbed rig and zero biases; the trajectory is known (frozen).
    rig = CameraRig(
        make_camera(),
        exp_se3(torch.tensor([0.01, -0.01, 0.005, 0.01, 0.01, -0.01], dtype=F64)) @ T_CAM_IMU,
        timeshift_cam_imu=0.0,
        line_delay=0.0,
        estimate_line_delay=True,
    )
    tilted = exp_se3(torch.tensor([0, 0, 0, 0.03, -0.02, 0], dtype=F64))[:3, :3] @ gravity  # same magnitude
    imu = ImuModel(NOISE, gravity=Gravity(tilted))
    objective = SplineFusionObjective(spline, imu=ImuResidual(imu), target=ReprojectionResidual(rig, sigma_px=0.5))
    objective.freeze("trajectory")
    names = [n for n, p in objective.named_parameters() if p.requires_grad]
    assert "trajectory.control_tangent" not in names and "target.rig.line_delay" in names
    # Gauss-Newton on the residual vector (scale-invariant, unlike a plain gradient method: a line
    # delay of 3e-5 s/row and a bias of 0.05 m/s^2 differ by four orders of magnitude).
    for _ in range(8):
        gauss_newton_step(objective, imu=imu_data, target=target)
    assert objective(imu=imu_data, target=target).item() < 1e-6
    error = inverse_se3(T_CAM_IMU) @ rig.T_cam_imu().detach()
    assert error[:3, 3].norm() < 1e-5 and (error[:3, :3] - torch.eye(3, dtype=F64)).abs().max() < 1e-6
    assert rig.timeshift.item() == pytest.approx(0.006, abs=1e-7)
    assert rig.line_delay.item() == pytest.approx(3e-5, abs=1e-8)
    assert torch.allclose(imu.gyroscope_bias.value.detach(), b_g, atol=1e-7)
    assert torch.allclose(imu.accelerometer_bias.value.detach(), b_a, atol=1e-5)
    assert torch.allclose(imu.gravity().detach(), gravity, atol=1e-6)
    with pytest.raises(ValueError, match="no parameter of the objective starts with 'camera'"):
        objective.freeze("camera")


def gauss_newton_step(objective, **data) -> None:
    names = [n for n, p in objective.named_parameters() if p.requires_grad]
    params = dict(objective.named_parameters())
    values = tuple(params[n].detach() for n in names)

    def residual(*vals):
        return torch.func.functional_call(objective, dict(zip(names, vals)), (), {**data, "vector": True})

    r = residual(*values)
    jacobians = torch.func.jacfwd(residual, argnums=tuple(range(len(names))))(*values)
    jac = torch.cat([j.reshape(r.shape[0], -1) for j in jacobians], 1)
    step = torch.linalg.lstsq(jac, -r.unsqueeze(-1)).solution.squeeze(-1)
    with torch.no_grad():
        offset = 0
        for n in names:
            numel = params[n].numel()
            params[n].add_(step[offset : offset + numel].view_as(params[n]))
            offset += numel


def test_batched_reprojection_equals_looped():
    spline = camera_facing_target(seed=8, batch=(2,))
    rig = rig_for()
    t_cam = frame_times(spline, 4, margin=0.1)
    singles = [SE3Spline.from_poses(spline.reference_poses[b], dt=spline.dt) for b in range(2)]
    sims = [
        simulate_target_observations(s, rig, TARGET, t_cam, pixel_noise=0.3, generator=torch.Generator().manual_seed(b))
        for b, s in enumerate(singles)
    ]
    batched = TargetObservations(
        t_cam.expand(2, -1),
        torch.stack([s.pixels for s in sims]),
        torch.stack([s.points_target for s in sims]),
        torch.stack([s.mask for s in sims]),
    )
    out = ReprojectionResidual(rig)(spline, batched)
    for b in range(2):
        assert torch.allclose(out[b], ReprojectionResidual(rig)(singles[b], sims[b]), atol=1e-12)
    assert math.isfinite(ReprojectionResidual(rig, reduction="mean")(spline, batched).item())


def test_spline_bias_prior_enters_the_objective():
    from torchspline import RdSpline, SplineBias

    spline = camera_facing_target(seed=9)
    start, end = spline.time_range
    points = torch.zeros(8, 3, dtype=F64)
    points[:, 0] = torch.linspace(0, 0.07, 8, dtype=F64)  # a drifting gyroscope bias
    bias = SplineBias(RdSpline(points, dt=(end - start) / 5, t0=start))
    imu = ImuModel(NOISE, gyroscope_bias=bias)
    data = simulate_imu(spline, imu, torch.linspace(start + 0.01, end - 0.01, 100, dtype=F64))
    parts = ImuResidual(imu)(spline, data)
    assert parts.gyroscope.abs().max() < 1e-9 and parts.accelerometer.abs().max() < 1e-9
    assert parts.bias_prior.shape == (3 * 5, 3) and parts.bias_prior.abs().max() > 0
    objective = SplineFusionObjective(spline, imu=ImuResidual(imu))
    assert objective(imu=data).item() == pytest.approx(parts.bias_prior.square().sum().item(), rel=1e-9)


@pytest.mark.parametrize("kernel", [None, Huber(2.0)], ids=["plain", "huber"])
def test_masked_out_imu_samples_count_for_nothing(kernel):
    # A masked-out sample stored as NaN (a dropped reading): with a robust kernel every gradient was NaN
    # (the mask's zero times the kernel's NaN derivative). One masked out because it lies past the
    # trajectory's end raised a TimeRangeError. Both now give what the same samples kept finite give.
    spline = camera_facing_target(seed=3)
    start, end = spline.time_range
    imu = ImuModel(NOISE, timeshift_spline_imu=0.003, estimate_timeshift=True)
    t = torch.linspace(start + 0.01, end - 0.01, 60, dtype=F64)
    data = simulate_imu(spline, imu, t, noise=True, generator=torch.Generator().manual_seed(4))
    mask = torch.ones(60, dtype=torch.bool)
    mask[[10, 59]] = False
    gyroscope, accelerometer, t_dropped = data.gyroscope.clone(), data.accelerometer.clone(), t.clone()
    gyroscope[10], accelerometer[10], t_dropped[59] = float("nan"), float("nan"), end + 1.0
    dropped = ImuMeasurements(t_dropped, gyroscope, accelerometer, mask)
    kept = ImuMeasurements(t, data.gyroscope, data.accelerometer, mask)
    results = []
    for samples in (dropped, kept):
        spline.control_tangent.grad, imu.timeshift.grad = None, None
        parts = ImuResidual(imu, kernel=kernel, reduction="sum")(spline, samples)
        (parts.gyroscope + parts.accelerometer).backward()
        results.append((parts.gyroscope.item(), parts.accelerometer.item(), spline.control_tangent.grad.clone(), imu.timeshift.grad))
    assert results[0][:2] == pytest.approx(results[1][:2], rel=1e-12) and results[0][0] > 0
    assert torch.isfinite(results[0][2]).all() and torch.allclose(results[0][2], results[1][2], rtol=1e-9, atol=1e-12)
    assert torch.allclose(results[0][3], results[1][3], rtol=1e-9)
    if kernel is None:  # the closed form, by the torch code (grad mode) and by the C loop (no_grad)
        for grad in (True, False):
            with torch.set_grad_enabled(grad):
                found, expected = (ImuResidual(imu).linearised(spline, samples) for samples in (dropped, kept))
            assert torch.isfinite(found.residual).all() and (found.residual[~mask] == 0).all()
            assert torch.equal(found.residual, expected.residual) and torch.equal(found.d_outputs, expected.d_outputs)


def test_bias_prior_terms_make_the_solver_minimise_the_fusion_objective():
    # imu_term has the gyroscope and accelerometer rows only: with a spline bias, Levenberg-Marquardt
    # minimised another objective than SplineFusionObjective's (18818 against 3.9e-25 in the review's
    # case), the bias spline unregularised. With bias_prior_terms the two agree.
    from torchspline import RdSpline, SplineBias
    from torchspline.residuals import bias_prior_terms, imu_term, pose_term
    from torchspline.solvers import levenberg_marquardt

    spline = camera_facing_target(seed=9)
    start, end = spline.time_range
    points = torch.zeros(8, 3, dtype=F64)
    points[:, 0] = 0.07 * torch.sin(torch.linspace(0, 6, 8, dtype=F64))  # a wandering gyroscope bias
    truth = ImuModel(NOISE, gyroscope_bias=SplineBias(RdSpline(points, dt=(end - start) / 5, t0=start)))
    data = simulate_imu(
        spline, truth, torch.linspace(start + 0.01, end - 0.01, 200, dtype=F64), noise=True, generator=torch.Generator().manual_seed(2)
    )
    t_poses = torch.linspace(start, end, 60, dtype=F64)
    with torch.no_grad():
        poses = pose_term(t_poses, spline.evaluate(t_poses, derivatives=0).pose, position_sigma_m=1e-4, rotation_sigma_rad=1e-4)
    for with_prior in (False, True):
        imu = ImuModel(NOISE, gyroscope_bias=SplineBias(RdSpline(torch.zeros(8, 3, dtype=F64), dt=(end - start) / 5, t0=start)))
        objective = SplineFusionObjective(spline, imu=ImuResidual(imu))
        objective.freeze("imu.imu.gravity")
        terms = [poses, imu_term(data), *(bias_prior_terms() if with_prior else [])]
        result = levenberg_marquardt(objective, spline, terms, max_iterations=20)
        assert result.converged, result.reason
        # The fusion objective's gradient in the bias's control points vanishes only with the prior rows.
        for p in objective.parameters():
            p.grad = None
        objective(imu=data).backward()
        gradient = imu.gyroscope_bias.spline.control_points.grad.abs().max().item()
        assert (gradient < 1e-6) if with_prior else (gradient > 1.0), (with_prior, gradient)
