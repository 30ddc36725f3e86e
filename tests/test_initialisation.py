"""Tests of the camera-IMU initialisation (torchspline.initialisation, with its steps in
torchspline.target_poses and torchspline.time_alignment).

Every estimate is computed from simulated measurements only; the simulation's true values appear in
assertions, never as inputs of the functions under test.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch
from helpers import EUROC_CAM0, EUROC_IMU_NOISE, random_walk_poses
from kornia.geometry.calibration import solve_pnp_dlt

from torchspline import CameraModel, CameraRig, ImuModel, ImuNoise, SE3Spline, target_poses, time_alignment
from torchspline.errors import IllConditionedError, InitialisationError, ShapeError, TorchsplineError
from torchspline.fit import fit_pose_spline
from torchspline.imu import ConstantBias, Gravity
from torchspline.initialisation import initial_gravity_and_bias, initial_gyroscope_bias, initialise_camera_imu
from torchspline.lie import exp_se3, exp_so3, inverse_se3, log_so3, matvec
from torchspline.records import TargetObservations
from torchspline.sim import grid_target, simulate_imu, simulate_target_observations
from torchspline.target_poses import _linearised_reprojection, _reprojection, target_poses_pnp
from torchspline.time_alignment import align_rotation, align_rotation_at_offset, estimate_time_offset, refine_offset_and_rotation

F64 = torch.float64
NOISE = ImuNoise(**EUROC_IMU_NOISE)
TARGET = grid_target(6, 6, 0.1)

# The truth of the simulated scene. 92 degrees about z and about 3 degrees about x and y; a lever arm of 3.0 cm.
T_CAM_IMU = exp_se3(torch.tensor([0.018, -0.024, 0.012, 0.06, -0.05, 1.60], dtype=F64))
TIMESHIFT = 0.012  # t_imu = t_cam + TIMESHIFT
GRAVITY = 9.81 * torch.nn.functional.normalize(torch.tensor([0.15, 0.95, -0.25], dtype=F64), dim=0)
GYROSCOPE_BIAS = torch.tensor([0.01, -0.02, 0.015], dtype=F64)
ACCELEROMETER_BIAS = torch.tensor([0.1, -0.05, 0.08], dtype=F64)
PIXEL_NOISE = 0.4
KNOT_SPACING = 0.2  # of the camera spline the initialisation fits: four frames per knot


def make_camera() -> CameraModel:
    return CameraModel(
        torch.tensor(EUROC_CAM0["intrinsics"], dtype=F64), "radtan", torch.tensor(EUROC_CAM0["coeffs"], dtype=F64), (752, 480)
    )


def waving_camera(
    k: int = 84, dt: float = 0.1, axes: tuple[float, float, float] = (1.0, 1.0, 1.0), cam_imu: torch.Tensor = T_CAM_IMU
) -> SE3Spline:
    """T_world_imu of an IMU whose camera sways 0.7-0.9 m in front of the target (z = 0 plane), looking
    along world +z and turning about all three axes (up to 0.3, 0.3 and 0.7 rad, at 1.38, 1.74 and 1.0 rad/s;
    frequencies and phases chosen so that the angular velocity's principal axes all reach 0.19 rad/s RMS
    over the recording); ``axes`` scales each."""
    t = torch.arange(k, dtype=F64) * dt
    angles = torch.stack([0.3 * torch.sin(1.38 * t + 0.5), 0.3 * torch.sin(1.74 * t), 0.7 * torch.sin(1.0 * t + 1.5)], -1)
    angles = angles * torch.tensor(axes, dtype=F64)
    position = torch.stack([0.25 + 0.1 * torch.sin(1.02 * t), 0.25 + 0.07 * torch.cos(0.78 * t), -0.8 + 0.08 * torch.sin(0.54 * t)], -1)
    world_cam = torch.eye(4, dtype=F64).repeat(k, 1, 1)
    world_cam[:, :3, :3] = exp_so3(angles)
    world_cam[:, :3, 3] = position
    return SE3Spline.from_poses(world_cam @ cam_imu, dt=dt)


def angle_deg(rotation_a: torch.Tensor, rotation_b: torch.Tensor) -> torch.Tensor:
    """Angles of ``rotation_a^T rotation_b`` in degrees, ``(...)``."""
    return log_so3(rotation_a.mT @ rotation_b).norm(dim=-1).rad2deg()


def direction_error_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    return math.degrees(math.acos(min(1.0, float(torch.dot(a, b) / (a.norm() * b.norm())))))


def make_scene(pixel_seed: int = 1, imu_seed: int = 2, *, cam_imu: torch.Tensor = T_CAM_IMU, imu_noise: bool = True) -> SimpleNamespace:
    """An 8 s recording: 20 Hz global-shutter frames (noise-free and with 0.4 px noise), a 200 Hz IMU."""
    trajectory = waving_camera(cam_imu=cam_imu)
    start, end = trajectory.time_range
    rig = CameraRig(make_camera(), cam_imu, timeshift_cam_imu=TIMESHIFT)
    t_cam = torch.arange(start + 0.05, end - 0.05 - TIMESHIFT, 0.05, dtype=F64)
    # A global shutter needs no exposure-row iterations.
    clean = simulate_target_observations(trajectory, rig, TARGET, t_cam, iterations=1)
    noisy = simulate_target_observations(
        trajectory, rig, TARGET, t_cam, pixel_noise=PIXEL_NOISE, iterations=1, generator=torch.Generator().manual_seed(pixel_seed)
    )
    imu = ImuModel(
        NOISE, gravity=Gravity(GRAVITY), gyroscope_bias=ConstantBias(GYROSCOPE_BIAS), accelerometer_bias=ConstantBias(ACCELEROMETER_BIAS)
    )
    imu_data = simulate_imu(
        trajectory, imu, torch.arange(start, end, 0.005, dtype=F64), noise=imu_noise, generator=torch.Generator().manual_seed(imu_seed)
    )
    truth_cam_target = cam_imu @ inverse_se3(trajectory.evaluate(t_cam + TIMESHIFT, derivatives=0).pose)
    return SimpleNamespace(trajectory=trajectory, t_cam=t_cam, clean=clean, noisy=noisy, imu=imu_data, truth_cam_target=truth_cam_target)


@pytest.fixture(scope="module")
def scene() -> SimpleNamespace:
    return make_scene()


@pytest.fixture(scope="module")
def noisy_poses(scene) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return target_poses_pnp(scene.noisy, make_camera())


@pytest.fixture(scope="module")
def camera_spline(scene, noisy_poses) -> SE3Spline:
    """T_target_cam in camera time, fitted to the PnP poses of the noisy frames (as initialise_camera_imu does)."""
    cam_target, ok, _ = noisy_poses
    spline, _ = fit_pose_spline(scene.t_cam[ok], inverse_se3(cam_target[ok]), KNOT_SPACING)
    return spline


def interior_grid(spline: SE3Spline, step: float = 0.005) -> torch.Tensor:
    start, end = spline.time_range
    return torch.arange(start + KNOT_SPACING, end - KNOT_SPACING, step, dtype=F64)


def test_scene_excites_every_rotation_axis(scene):
    omega = scene.imu.gyroscope - scene.imu.gyroscope.mean(0)
    principal = torch.linalg.svdvals(omega) / math.sqrt(omega.shape[0])  # rad/s along the principal axes
    assert principal.min() > 0.15 and principal.min() / principal.max() > 0.3
    assert scene.clean.mask.sum(-1).min() >= 20, "the target stays in view"


# --------------------------------------------------------------------------------------------------
# PnP


def test_pnp_is_exact_on_noise_free_frames(scene):
    cam_target, ok, rms_px = target_poses_pnp(scene.clean, make_camera())
    assert cam_target.dtype == F64 and cam_target.shape == (scene.t_cam.shape[0], 4, 4)
    assert bool(ok.all())
    error = inverse_se3(scene.truth_cam_target) @ cam_target
    assert error[:, :3, 3].norm(dim=-1).max() < 1e-6  # m; the brief asks 1 mm
    assert angle_deg(scene.truth_cam_target[:, :3, :3], cam_target[:, :3, :3]).max() < 1e-6  # the brief asks 0.05 deg
    assert rms_px.max() < 1e-6


def test_pnp_with_pixel_noise(scene, noisy_poses):
    cam_target, ok, rms_px = noisy_poses
    assert bool(ok.all())
    # The optimum leaves sigma * sqrt(2 (1 - 6 / 2N)) px: 0.54 px for N = 36.
    assert 0.45 < rms_px.median() < 0.62
    error = inverse_se3(scene.truth_cam_target) @ cam_target
    translation_mm = error[:, :3, 3].norm(dim=-1) * 1e3
    rotation_deg = angle_deg(scene.truth_cam_target[:, :3, :3], cam_target[:, :3, :3])
    # Measured: median 0.81 mm and 0.18 deg, 95th percentile 2.3 mm and 0.39 deg, worst 3.1 mm and 0.52 deg;
    # over ten noise seeds at most 0.83 mm, 0.21 deg (median), 2.4 mm, 0.48 deg (95%) and 4.1 mm, 0.62 deg
    # (worst frame). The spread comes from the geometry: the RMS is at its optimum.
    assert translation_mm.median() < 1.5 and rotation_deg.median() < 0.3
    assert translation_mm.quantile(0.95) < 3.0 and rotation_deg.quantile(0.95) < 0.6
    assert translation_mm.max() < 6.0 and rotation_deg.max() < 1.0


def test_pnp_in_chunks_of_frames_gives_the_same_poses(monkeypatch, scene, noisy_poses):
    # Each frame is solved on its own: chunks of 7 frames (the last one short) give the poses of one chunk.
    monkeypatch.setattr(target_poses, "_PNP_CHUNK_FRAMES", 7)
    refined = []
    refine = target_poses._refine_poses
    monkeypatch.setattr(
        target_poses, "_refine_poses", lambda camera, start, *args: refined.append(start.shape[0]) or refine(camera, start, *args)
    )
    cam_target, ok, rms_px = target_poses_pnp(scene.noisy, make_camera())
    frames = scene.t_cam.shape[0]
    assert refined == [7] * (frames // 7) + ([frames % 7] if frames % 7 else []) and len(refined) > 1
    whole_cam_target, whole_ok, whole_rms_px = noisy_poses
    assert torch.equal(ok, whole_ok)
    # Not to the last bit: batched kernels round by batch, and a frame near its stopping test may take one step more (1.3e-9 here).
    assert (cam_target - whole_cam_target).abs().max() < 1e-8 and (rms_px - whole_rms_px).abs().max() < 1e-8


def test_linear_start_is_exact_and_refinement_reduces_the_error(scene):
    frames = TargetObservations(scene.t_cam[:10], scene.noisy.pixels[:10], scene.noisy.points_target[:10], scene.noisy.mask[:10])
    _, _, linear_rms = target_poses_pnp(frames, make_camera(), refine_iterations=0)
    _, _, refined_rms = target_poses_pnp(frames, make_camera())
    assert bool((refined_rms <= linear_rms + 1e-12).all()) and refined_rms.mean() < linear_rms.mean()
    clean = TargetObservations(scene.t_cam[:10], scene.clean.pixels[:10], scene.clean.points_target[:10], scene.clean.mask[:10])
    linear, ok, _ = target_poses_pnp(clean, make_camera(), refine_iterations=0)
    assert bool(ok.all())
    assert (inverse_se3(scene.truth_cam_target[:10]) @ linear - torch.eye(4, dtype=F64)).abs().max() < 1e-9


def test_refinement_stops_each_frame_at_its_optimum(scene):
    # Frames stop on their own (relative decrease below 1e-12): each at a stationary point of its
    # reprojection cost, and more allowed steps change nothing.
    frames = TargetObservations(scene.t_cam[:40], scene.noisy.pixels[:40], scene.noisy.points_target[:40], scene.noisy.mask[:40])
    poses, ok, _ = target_poses_pnp(frames, make_camera())
    longer, _, _ = target_poses_pnp(frames, make_camera(), refine_iterations=40)
    assert bool(ok.all()) and (poses - longer).abs().max() < 1e-8
    linear, _, _ = target_poses_pnp(frames, make_camera(), refine_iterations=0)

    def gradient(cam_target: torch.Tensor) -> torch.Tensor:
        delta = torch.zeros(40, 6, dtype=F64, requires_grad=True)
        residual, _ = _reprojection(make_camera(), cam_target, delta, frames.points_target, frames.pixels, frames.mask)
        return torch.autograd.grad(residual.square().sum(), delta)[0].norm(dim=-1)

    assert bool((gradient(poses) < 1e-6 * gradient(linear)).all())


def test_refinement_jacobian_in_closed_form_equals_forward_mode(scene):
    # The PnP refinement's closed-form Jacobian against forward mode through _reprojection, masked
    # points included; with estimated intrinsics there is none (the refinement then uses forward mode).
    frames = slice(0, 30)
    points, pixels, mask = scene.noisy.points_target[frames], scene.noisy.pixels[frames], scene.noisy.mask[frames].clone()
    mask[:, ::5] = False
    poses, _, _ = target_poses_pnp(TargetObservations(scene.t_cam[frames], pixels, points, mask), make_camera())
    poses = poses @ exp_se3(torch.tensor([0.01, -0.02, 0.03, 0.02, 0.01, -0.03], dtype=F64))  # away from the optimum
    residual, jacobian = _linearised_reprojection(make_camera(), poses, points, pixels, mask)

    def shared(delta):
        return _reprojection(make_camera(), poses, delta.expand(30, 6), points, pixels, mask)[0]

    expected = torch.func.jacfwd(shared)(torch.zeros(6, dtype=F64))
    assert torch.equal(residual, shared(torch.zeros(6, dtype=F64)))
    assert (jacobian - expected).abs().max() <= 1e-12 * expected.abs().max()
    assert bool((jacobian[~mask] == 0).all())
    estimated = make_camera()
    estimated.intrinsics.requires_grad_(True)
    assert _linearised_reprojection(estimated, poses, points, pixels, mask) is None


def test_gravity_and_bias_repeat_to_the_bit():
    # The same input gives the same answer whatever the process's memory looks like (LAPACK's default
    # least-squares driver on the CPU did not: repeated calibrations of one recording differed).
    gen = torch.Generator().manual_seed(4)
    rotation = exp_so3(0.5 * torch.randn(5000, 3, generator=gen, dtype=F64))
    acceleration = torch.randn(5000, 3, generator=gen, dtype=F64)
    accelerometer = torch.randn(5000, 3, generator=gen, dtype=F64)
    first = initial_gravity_and_bias(rotation, acceleration, accelerometer)
    churn = []
    for i in range(30):
        churn.append(torch.empty(1 + (i * 7919) % 50000, dtype=F64))  # other allocations in between
        again = initial_gravity_and_bias(rotation.clone(), acceleration.clone(), accelerometer.clone())
        assert torch.equal(again[0], first[0]) and torch.equal(again[1], first[1]) and again[2] == first[2]


def test_kornia_dlt_rejects_the_planar_grid():
    # Why target_poses_pnp starts planar frames from a homography (numbers in _initial_poses).
    points = TARGET.unsqueeze(0)
    pixels = points[..., :2] / (points[..., 2:] + 1.0)
    with pytest.raises(AssertionError, match="plane"):
        solve_pnp_dlt(points, pixels, torch.eye(3, dtype=F64).unsqueeze(0))


def test_pnp_of_a_non_planar_target_uses_the_dlt():
    # A box corner: the grid plus a 6x3 grid coming out of it towards the camera (no points are coplanar with it).
    x, z = torch.meshgrid(torch.arange(6, dtype=F64) * 0.1, torch.arange(1, 4, dtype=F64) * -0.05, indexing="ij")
    points = torch.cat([TARGET, torch.stack([x.flatten(), torch.full_like(x.flatten(), 0.5), z.flatten()], -1)])
    cam_target = exp_se3(torch.tensor([[-0.25, -0.3, 0.9, 0.1, -0.15, 0.2], [-0.2, -0.2, 1.0, -0.2, 0.1, -0.5]], dtype=F64))
    camera = make_camera()
    pixels, valid = camera.project(matvec(cam_target[:, None, :3, :3], points) + cam_target[:, None, :3, 3])
    assert bool(valid.all())
    data = TargetObservations(torch.tensor([0.0, 0.1], dtype=F64), pixels, points.expand(2, -1, -1).clone())
    for iterations in (0, 10):
        estimate, ok, rms_px = target_poses_pnp(data, camera, refine_iterations=iterations)
        assert bool(ok.all()) and rms_px.max() < 1e-6
        assert (inverse_se3(cam_target) @ estimate - torch.eye(4, dtype=F64)).abs().max() < 1e-9


def test_pnp_of_a_nearly_planar_target_also_starts_from_its_plane():
    # A 6x6 grid of 5 cm with one corner 1 cm off its plane (planarity ratio 0.018, so kornia's DLT):
    # 3 of 5 noise-free frames stopped at 79 px. From the plane's homography too, every frame is exact.
    from torchspline.camera import CameraModel
    from torchspline.target_poses import _plane_frames

    points = grid_target(6, 6, 0.05).clone()
    points[0, 2] = 0.01
    generator = torch.Generator().manual_seed(0)
    frames = 5
    translation = torch.tensor([[-0.12, -0.12, 0.8]], dtype=F64).expand(frames, 3) + 0.02 * torch.randn(
        frames, 3, generator=generator, dtype=F64
    )
    cam_target = exp_se3(torch.cat([translation, 0.2 * torch.randn(frames, 3, generator=generator, dtype=F64)], -1))
    camera = CameraModel(torch.tensor([500.0, 500.0, 320.0, 240.0], dtype=F64), resolution=(640, 480))
    pixels, valid = camera.project(matvec(cam_target[:, None, :3, :3], points) + cam_target[:, None, :3, 3])
    assert bool(valid.all())
    data = TargetObservations(torch.arange(frames, dtype=F64), pixels, points.expand(frames, -1, -1).clone())
    ratio = _plane_frames(data.points_target, torch.ones(frames, 36, dtype=torch.bool))[1]
    assert bool((ratio > 0.01).all() & (ratio < 0.1).all())
    estimate, ok, rms_px = target_poses_pnp(data, camera)
    assert bool(ok.all()) and rms_px.max() < 1e-6
    assert (inverse_se3(cam_target) @ estimate - torch.eye(4, dtype=F64)).abs().max() < 1e-9


def test_pnp_flags_frames_it_cannot_use(scene):
    frames = 4
    pixels = scene.noisy.pixels[:frames].clone()
    mask = scene.noisy.mask[:frames].clone()
    mask[0, 5:] = False  # five corners only
    pixels[1, :12] += 40.0  # a third of the corners mismatched
    pixels[2, 30:] = math.nan  # padding of undetected corners
    mask[2, 30:] = False
    data = TargetObservations(scene.t_cam[:frames], pixels, scene.noisy.points_target[:frames], mask)
    cam_target, ok, rms_px = target_poses_pnp(data, make_camera())
    assert ok.tolist() == [False, False, True, True]
    assert bool(torch.isnan(cam_target[0]).all()) and math.isnan(rms_px[0])
    assert rms_px[1] > 2.0 and torch.isfinite(cam_target[1]).all(), "solved, but rejected by its RMS"
    assert math.isfinite(rms_px[2]) and rms_px[2] < 1.0
    assert target_poses_pnp(data, make_camera(), max_rms_px=100.0)[1][1]


COLLINEAR = {"row": list(range(6)), "column": [0, 6, 12, 18, 24, 30], "diagonal": [0, 7, 14, 21, 28, 35]}
# A column and one corner more: no four in general position, so no homography; PnP had stopped in
# local minima 37 deg off at 0.04-1.86 px (the review's scenario).
COLLINEAR["column and one"] = [3, 9, 15, 21, 27, 33, 5]


@pytest.mark.parametrize("corners", list(COLLINEAR.values()), ids=list(COLLINEAR))
def test_pnp_leaves_a_frame_of_collinear_corners_unsolved(scene, corners):
    # One frame of four sees one line of the grid (an occluded board): that frame is not solved, the
    # others are (the line's homography was all NaN, and the rotation from it raised a LinAlgError).
    frames = 4
    mask = scene.noisy.mask[:frames].clone()
    mask[1] = False
    mask[1, corners] = True
    data = TargetObservations(scene.t_cam[:frames], scene.noisy.pixels[:frames], scene.noisy.points_target[:frames], mask)
    cam_target, ok, rms_px = target_poses_pnp(data, make_camera())
    assert ok.tolist() == [True, False, True, True]
    assert bool(torch.isnan(cam_target[1]).all()) and math.isnan(rms_px[1])


def test_pnp_solves_a_line_of_corners_and_two_more(scene):
    frames = 4
    mask = scene.noisy.mask[:frames].clone()
    mask[1] = False
    mask[1, [3, 9, 15, 21, 27, 33, 5, 34]] = True  # a column and two corners off it
    data = TargetObservations(scene.t_cam[:frames], scene.noisy.pixels[:frames], scene.noisy.points_target[:frames], mask)
    assert target_poses_pnp(data, make_camera())[1].tolist() == [True, True, True, True]


def test_pnp_rejects_bad_arguments(scene):
    with pytest.raises(InitialisationError, match="min_points must be an int >= 4"):
        target_poses_pnp(scene.noisy, make_camera(), min_points=3)
    with pytest.raises(InitialisationError, match="max_rms_px must be a positive number"):
        target_poses_pnp(scene.noisy, make_camera(), max_rms_px=0.0)
    two = (2, -1, -1, -1)
    batched = TargetObservations(scene.t_cam.expand(2, -1), scene.noisy.pixels.expand(*two), scene.noisy.points_target.expand(*two))
    with pytest.raises(ShapeError, match=r"observations.t_cam_s must have shape \(F,\)"):
        target_poses_pnp(batched, make_camera())


# --------------------------------------------------------------------------------------------------
# Rotation


def random_angular_velocity(count: int, seed: int, scale=(1.0, 1.0, 1.0)) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(count, 3, generator=gen, dtype=F64) * torch.tensor(scale, dtype=F64)


def test_align_rotation_recovers_the_rotation_despite_a_gyroscope_bias():
    # A net turn (mean 0.3 rad/s) is where an uncentred fit suffers from the bias.
    w_imu = random_angular_velocity(500, seed=0, scale=(0.3, 0.3, 0.3)) + torch.tensor([0.0, 0.3, 0.0], dtype=F64)
    gen = torch.Generator().manual_seed(1)
    w_cam = matvec(T_CAM_IMU[:3, :3], w_imu) + 0.01 * torch.randn(500, 3, generator=gen, dtype=F64)
    gyroscope = w_imu + torch.tensor([0.05, -0.04, 0.03], dtype=F64)
    estimate = align_rotation(w_cam, gyroscope)
    assert torch.allclose(estimate.mT @ estimate, torch.eye(3, dtype=F64), atol=1e-12) and torch.linalg.det(estimate) > 0
    centred_error = angle_deg(estimate, T_CAM_IMU[:3, :3])
    assert centred_error < 0.3  # noise 0.01 rad/s against 0.3 rad/s per axis, 500 samples
    assert angle_deg(align_rotation(w_cam, gyroscope, centred=False), T_CAM_IMU[:3, :3]) > 5 * centred_error


def test_align_rotation_returns_a_proper_rotation_for_mirrored_data():
    w_imu = random_angular_velocity(50, seed=2)
    mirrored = w_imu * torch.tensor([1.0, 1.0, -1.0], dtype=F64)  # the best orthogonal fit is a reflection
    estimate = align_rotation(mirrored, w_imu)
    assert torch.linalg.det(estimate).item() == pytest.approx(1.0, abs=1e-12)
    assert torch.allclose(estimate.mT @ estimate, torch.eye(3, dtype=F64), atol=1e-12)


def test_align_rotation_on_two_axis_motion_whose_best_orthogonal_fit_is_a_reflection():
    # Rotation about two axes (the third 1 % excited) with noisy camera rates: det(U V^T) = -1 for these
    # seeds, and the Kabsch sign belongs on the cross-covariance's weakest direction. Applied to U V^T
    # (all singular values 1) it flipped an arbitrary one: 89.2 and 89.0 deg off; 1.05 and 0.71 now.
    from torchspline.time_alignment import _alignment_costs

    rotation = exp_so3(torch.tensor([0.3, -0.2, 1.5], dtype=F64))
    axes = exp_so3(torch.tensor([0.7, 0.4, -0.9], dtype=F64))
    for seed in (27, 34):
        gen = torch.Generator().manual_seed(seed)
        w_imu = (torch.randn(50, 3, generator=gen, dtype=F64) * torch.tensor([1.0, 0.5, 0.01], dtype=F64)) @ axes.mT
        w_cam = w_imu @ rotation.mT + 0.05 * torch.randn(50, 3, generator=gen, dtype=F64)
        centred_cam, centred_imu = w_cam - w_cam.mean(0), w_imu - w_imu.mean(0)
        u, _, vh = torch.linalg.svd(centred_cam.mT @ centred_imu)
        assert torch.linalg.det(u @ vh) < 0  # the case at hand
        estimate = align_rotation(w_cam, w_imu)
        assert angle_deg(estimate, rotation) < 1.5 and torch.linalg.det(estimate) > 0
        # The offset search's cost is that of the same fit.
        cost = _alignment_costs(w_cam[None], w_imu[None], torch.ones(1, 50, dtype=torch.bool))
        assert torch.allclose(cost, (centred_cam - centred_imu @ estimate.mT).square().sum().unsqueeze(0))


def test_align_rotation_refuses_single_axis_motion():
    t = torch.linspace(0, 5, 1000, dtype=F64)
    gen = torch.Generator().manual_seed(3)
    w_imu = torch.sin(2 * t).unsqueeze(-1) * torch.tensor([0.3, -0.5, 0.8], dtype=F64)  # about one axis only
    w_imu = w_imu + 2.4e-3 * torch.randn(1000, 3, generator=gen, dtype=F64)  # the scene's gyroscope noise
    w_cam = matvec(T_CAM_IMU[:3, :3], w_imu) + 0.02 * torch.randn(1000, 3, generator=gen, dtype=F64)
    with pytest.raises(IllConditionedError, match="at least two axes"):
        align_rotation(w_cam, w_imu)
    # The same from a simulated recording that rotates about the camera's optical axis only.
    trajectory = waving_camera(k=30, axes=(0.0, 0.0, 1.0))
    start, end = trajectory.time_range
    t_imu = torch.arange(start, end, 0.005, dtype=F64)
    imu_data = simulate_imu(trajectory, ImuModel(NOISE), t_imu, noise=True, generator=gen)
    w_cam = matvec(T_CAM_IMU[:3, :3], trajectory.evaluate(t_imu, derivatives=1).angular_velocity_body.detach())
    with pytest.raises(IllConditionedError):
        align_rotation(w_cam + 0.02 * torch.randn(w_cam.shape, generator=gen, dtype=F64), imu_data.gyroscope)
    assert isinstance(IllConditionedError("x"), TorchsplineError) and isinstance(IllConditionedError("x"), ValueError)


def test_align_rotation_rejects_bad_shapes():
    with pytest.raises(ShapeError, match=r"angular_velocity_imu must have shape \(M, 3\) with M = 5"):
        align_rotation(torch.zeros(5, 3, dtype=F64), torch.zeros(4, 3, dtype=F64))
    with pytest.raises(ShapeError, match="M >= 3"):
        align_rotation(torch.zeros(2, 3, dtype=F64), torch.zeros(2, 3, dtype=F64))


# --------------------------------------------------------------------------------------------------
# Clock offset


@pytest.mark.parametrize("offset", [0.0537, -0.0262])
def test_time_offset_between_grid_lags_comes_from_the_parabola_through_the_peak(offset):
    # On a 10 ms grid the best lag is 50 or -30 ms; the vertex of the parabola through it and its two
    # neighbours lies towards the true offset (a smooth peak is nearly parabolic there): within 1.5 ms,
    # where the vertex mirrored about the best lag is 4-8 ms off.
    def pulses(s: torch.Tensor) -> torch.Tensor:
        return torch.exp(-(((s - 0.8) / 0.08) ** 2)) + 0.6 * torch.exp(-(((s - 1.5) / 0.12) ** 2))

    t_a = torch.arange(0.0, 2.5, 0.005, dtype=F64)
    t_b = torch.arange(0.002, 2.4, 0.005, dtype=F64)
    estimate = estimate_time_offset(t_a, pulses(t_a), t_b, pulses(t_b - offset), resolution_s=0.01)
    assert estimate == pytest.approx(offset, abs=1.5e-3)


@pytest.mark.parametrize("offset", [0.0123, -0.0071])
def test_time_offset_sign_convention(offset):
    # signal_b is signal_a delayed by `offset`: s_b(t + offset) = s_a(t).
    def pulses(s: torch.Tensor) -> torch.Tensor:
        return torch.exp(-(((s - 0.8) / 0.04) ** 2)) + 0.6 * torch.exp(-(((s - 1.5) / 0.07) ** 2))

    t_a = torch.arange(0.0, 2.5, 0.05, dtype=F64)  # 20 Hz, like camera frames
    t_b = torch.arange(0.013, 2.4, 0.005, dtype=F64)  # 200 Hz, another start
    estimate = estimate_time_offset(t_a, pulses(t_a), t_b, pulses(t_b - offset))
    assert estimate == pytest.approx(offset, abs=2e-4)
    assert estimate_time_offset(t_b, pulses(t_b - offset), t_a, pulses(t_a)) == pytest.approx(-offset, abs=2e-4)
    # Scale and mean of either signal do not matter; neither does the number of channels.
    assert estimate_time_offset(t_a, 3.0 * pulses(t_a) + 7.0, t_b, pulses(t_b - offset)) == pytest.approx(estimate, abs=1e-9)
    two = lambda s: torch.stack([pulses(s), pulses(2.3 - s)], -1)  # noqa: E731
    assert estimate_time_offset(t_a, two(t_a), t_b, two(t_b - offset)) == pytest.approx(offset, abs=2e-4)


def test_time_offset_of_the_scene(scene, camera_spline):
    """Kalibr's timeshift_cam_imu from the gyroscope and the camera spline: magnitudes, then jointly with R_cam_imu."""
    t_grid = interior_grid(camera_spline)
    w_cam = camera_spline.evaluate(t_grid, derivatives=1).angular_velocity_body.detach()
    t_imu, gyroscope = scene.imu.t_s, scene.imu.gyroscope
    coarse = estimate_time_offset(t_grid, w_cam.norm(dim=-1), t_imu, gyroscope.norm(dim=-1))
    # The gyroscope bias (0.027 rad/s) distorts |w| along the motion: 7 ms off here.
    assert abs(coarse - TIMESHIFT) < 0.02
    timeshift, rotation = refine_offset_and_rotation(camera_spline, t_imu, gyroscope, coarse, margin_s=KNOT_SPACING)
    assert abs(timeshift - TIMESHIFT) < 1e-3
    assert angle_deg(rotation, T_CAM_IMU[:3, :3]) < 0.5

    # The search's answer is the minimum of the centred Kabsch residual, found here by a dense scan.
    # (The samples it uses: inside the spline by the margin plus the searched 50 ms at the start.)
    start, end = camera_spline.time_range
    inside = (t_imu - coarse >= start + KNOT_SPACING + 0.05) & (t_imu - coarse <= end - KNOT_SPACING - 0.05)

    def kabsch_residual(offset: float) -> float:
        w_cam = camera_spline.evaluate(t_imu[inside] - offset, derivatives=1).angular_velocity_body.detach()
        w_imu = gyroscope[inside].to(F64)
        r = align_rotation(w_cam, w_imu, min_excitation=0.0)
        return float(((w_cam - w_cam.mean(0)) - (w_imu - w_imu.mean(0)) @ r.mT).square().sum())

    scan = [timeshift + 2e-6 * k for k in range(-30, 31)]
    best = min(scan, key=kabsch_residual)
    assert abs(best - timeshift) < 1.2e-5
    # The same with bias-free angular velocities from the true trajectory (a check of the method alone).
    t_true = t_imu[100:-100]
    speed = scene.trajectory.evaluate(t_true, derivatives=1).angular_velocity_body.detach().norm(dim=-1)
    exact = estimate_time_offset(t_true - TIMESHIFT, speed, t_imu, (gyroscope - GYROSCOPE_BIAS).norm(dim=-1))
    assert abs(exact - TIMESHIFT) < 2e-4
    same = align_rotation_at_offset(camera_spline, t_imu, gyroscope, timeshift, margin_s=KNOT_SPACING)
    assert torch.allclose(same, rotation, atol=1e-12)
    with pytest.raises(InitialisationError, match="edge of the searched range"):
        refine_offset_and_rotation(camera_spline, t_imu, gyroscope, TIMESHIFT + 0.1, search_s=0.02, margin_s=KNOT_SPACING)


def _direct_lagged_sums(t_a, values_a, t_b, values_b, start, resolution, length, lags):
    """_lagged_sums's sums by their definition, one lag at a time, on the whole grid at once."""
    grid = start + resolution * torch.arange(length, dtype=F64)
    a, ma = time_alignment._resample(t_a, values_a, grid)
    b, mb = time_alignment._resample(t_b, values_b, grid)
    a, b = a - torch.where(ma.unsqueeze(-1), values_a.mean(0), 0.0), b - torch.where(mb.unsqueeze(-1), values_b.mean(0), 0.0)
    ma, mb = ma.to(F64).unsqueeze(-1), mb.to(F64).unsqueeze(-1)
    pad = lambda x: torch.cat([x.new_zeros(lags, x.shape[-1]), x, x.new_zeros(lags, x.shape[-1])])  # noqa: E731
    b_pad, mb_pad = pad(b), pad(mb)
    rows = []
    for k in range(-lags, lags + 1):
        bk, mbk = b_pad[lags + k : lags + k + length], mb_pad[lags + k : lags + k + length]
        products = [a * bk, a * mbk, ma * bk, a * a * mbk, ma * bk * bk, ma * mbk]
        rows.append(torch.cat([p.sum(0) for p in products]))
    return torch.stack(rows, -1), float(ma.sum()), float(mb.sum())


@pytest.mark.parametrize("group_points", [1 << 14, 1 << 20])
def test_lagged_sums_in_chunks_equal_their_definition(monkeypatch, group_points):
    # A grid of 40,001 points at 60 lags: transforms of 2^14 points, 3 chunks of a's grid; with
    # 2^14 points per group each chunk is transformed alone, with 2^20 all three together.
    monkeypatch.setattr(time_alignment, "_GROUP_POINTS", group_points)
    sizes = []
    rfft = torch.fft.rfft
    monkeypatch.setattr(torch.fft, "rfft", lambda x, n, *args: sizes.append(x.shape[:-2].numel() * n) or rfft(x, n, *args))
    gen = torch.Generator().manual_seed(3)
    t_a = torch.sort(torch.rand(900, generator=gen, dtype=F64) * 3.6 + 0.2).values
    t_b = torch.arange(0.013, 4.1, 0.005, dtype=F64)
    values_a, values_b = torch.randn(900, 2, generator=gen, dtype=F64), torch.randn(t_b.shape[0], 2, generator=gen, dtype=F64)
    start, resolution, length, lags = 0.1, 1e-4, 40001, 60
    got, points_a, points_b = time_alignment._lagged_sums(
        (t_a, values_a, values_a.mean(0)), (t_b, values_b, values_b.mean(0)), start, resolution, length, lags
    )
    expected, expected_a, expected_b = _direct_lagged_sums(t_a, values_a, t_b, values_b, start, resolution, length, lags)
    assert got.shape == (11, 2 * lags + 1)
    assert torch.allclose(got, expected, rtol=1e-10, atol=1e-8 * float(expected.abs().max()))
    assert (points_a, points_b) == (expected_a, expected_b)
    # The working memory follows the group, not the grid: no transform of more points than it holds.
    assert len(sizes) == 2 * math.ceil(3 / max(1, group_points >> 14)) and max(sizes) <= max(group_points, 1 << 14)


def test_time_offset_of_a_long_recording_is_the_same_in_chunks(monkeypatch):
    # 200 s at 0.1 ms: a 2M-point grid, in groups of 2^20 or 2^16 points, against one group of all.
    gen = torch.Generator().manual_seed(5)
    t_b = torch.arange(0.0, 200.0, 0.005, dtype=F64)
    t_a = torch.arange(1.0, 198.0, 0.05, dtype=F64)
    freqs, phases = torch.rand(12, generator=gen, dtype=F64) * 4, torch.rand(12, generator=gen, dtype=F64) * 6
    signal = lambda s: torch.sin(s.unsqueeze(-1) * freqs + phases).sum(-1)  # noqa: E731
    noisy_b = signal(t_b - 0.0213) + 0.05 * torch.randn(t_b.shape[0], generator=gen, dtype=F64)
    estimates = []
    for points in (1 << 16, 1 << 20, 1 << 23):
        monkeypatch.setattr(time_alignment, "_GROUP_POINTS", points)
        estimates.append(estimate_time_offset(t_a, signal(t_a), t_b, noisy_b))
    assert estimates[0] == pytest.approx(0.0213, abs=2e-4)
    assert max(estimates) - min(estimates) < 1e-12


def test_time_offset_rejects_what_it_cannot_resolve():
    t = torch.linspace(0.0, 3.0, 601, dtype=F64)
    bump = lambda s: torch.exp(-(((s - 1.5) / 0.3) ** 2))  # noqa: E731
    with pytest.raises(InitialisationError, match=r"peaks at d = \+0\.3000 s .*widen max_offset_s"):  # found beyond, refused
        estimate_time_offset(t, bump(t), t, bump(t - 0.3), max_offset_s=0.1)
    with pytest.raises(InitialisationError, match="non-constant signals"):
        estimate_time_offset(t, torch.ones_like(t), t, bump(t))
    with pytest.raises(InitialisationError, match="resolution_s must be at most"):
        estimate_time_offset(t, bump(t), t, bump(t), max_offset_s=0.1, resolution_s=0.08)
    with pytest.raises(InitialisationError, match="strictly increasing"):
        estimate_time_offset(t.flip(0), bump(t), t, bump(t))
    with pytest.raises(ShapeError, match="float64 seconds"):
        estimate_time_offset(t.float(), bump(t), t, bump(t))
    with pytest.raises(ShapeError, match=r"\(M,\) or \(M, C\)"):
        estimate_time_offset(t, bump(t), t, bump(t).unsqueeze(-1))


# --------------------------------------------------------------------------------------------------
# Gravity and biases


def test_gravity_and_bias_are_exact_on_consistent_data():
    gen = torch.Generator().manual_seed(4)
    rotation = exp_so3(0.5 * torch.randn(200, 3, generator=gen, dtype=F64))
    acceleration = torch.randn(200, 3, generator=gen, dtype=F64)
    specific_force = matvec(rotation.mT, acceleration - GRAVITY) + ACCELEROMETER_BIAS
    gravity, bias, rms = initial_gravity_and_bias(rotation, acceleration, specific_force)
    assert torch.allclose(gravity, GRAVITY, atol=1e-10) and torch.allclose(bias, ACCELEROMETER_BIAS, atol=1e-10)
    assert rms < 1e-10
    gyro_bias = initial_gyroscope_bias(acceleration, matvec(T_CAM_IMU[:3, :3].mT, acceleration) + GYROSCOPE_BIAS, T_CAM_IMU[:3, :3])
    assert torch.allclose(gyro_bias, GYROSCOPE_BIAS, atol=1e-12)


def test_gravity_and_bias_refuse_rotation_about_one_axis():
    angles = torch.linspace(-0.5, 0.5, 100, dtype=F64)
    rotation = exp_so3(angles.unsqueeze(-1) * torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    specific_force = matvec(rotation.mT, -GRAVITY.expand(100, 3)) + ACCELEROMETER_BIAS
    with pytest.raises(IllConditionedError, match="separate gravity from the accelerometer bias"):
        initial_gravity_and_bias(rotation, torch.zeros(100, 3, dtype=F64), specific_force)


def test_gravity_and_biases_of_the_scene(scene, camera_spline):
    t_imu, gyroscope = scene.imu.t_s, scene.imu.gyroscope
    t_grid = interior_grid(camera_spline)
    w_cam = camera_spline.evaluate(t_grid, derivatives=1).angular_velocity_body.detach()
    coarse = estimate_time_offset(t_grid, w_cam.norm(dim=-1), t_imu, gyroscope.norm(dim=-1))
    timeshift, rotation = refine_offset_and_rotation(camera_spline, t_imu, gyroscope, coarse, margin_s=KNOT_SPACING)
    inside = (t_imu - timeshift >= t_grid[0]) & (t_imu - timeshift <= t_grid[-1])
    camera = camera_spline.evaluate(t_imu[inside] - timeshift, derivatives=2)
    gravity, accelerometer_bias, rms = initial_gravity_and_bias(
        camera.pose[:, :3, :3].detach() @ rotation, camera.acceleration_world.detach(), scene.imu.accelerometer[inside]
    )
    # The IMU is placed at the camera's origin: the 3.0 cm lever arm alone tilts gravity by 0.39 degrees.
    assert direction_error_deg(gravity, GRAVITY) < 1.0
    assert gravity.norm().item() == pytest.approx(9.81, abs=0.1)
    assert (accelerometer_bias - ACCELEROMETER_BIAS).norm() < 0.15
    assert 0.05 < rms < 0.5  # m/s^2: the spline's acceleration noise dominates
    gyroscope_bias = initial_gyroscope_bias(camera.angular_velocity_body.detach(), gyroscope[inside], rotation)
    assert (gyroscope_bias - GYROSCOPE_BIAS).norm() < 2e-3


# --------------------------------------------------------------------------------------------------
# All together


def test_initialise_camera_imu(scene):
    init = initialise_camera_imu(
        scene.noisy, make_camera(), scene.imu.t_s, scene.imu.gyroscope, scene.imu.accelerometer, knot_spacing_s=KNOT_SPACING
    )
    assert bool(init.pnp_ok.all()) and init.T_cam_target.shape == (scene.t_cam.shape[0], 4, 4)
    assert angle_deg(init.T_cam_imu[:3, :3], T_CAM_IMU[:3, :3]) < 0.5
    assert torch.equal(init.T_cam_imu[:3, 3], torch.zeros(3, dtype=F64)), "the translation is left to the joint refinement"
    assert torch.equal(init.T_cam_imu[3], torch.tensor([0, 0, 0, 1.0], dtype=F64))
    assert abs(init.timeshift_cam_imu - TIMESHIFT) < 1e-3
    assert direction_error_deg(init.gravity_world, GRAVITY) < 1.0
    assert (init.gyroscope_bias - GYROSCOPE_BIAS).norm() < 2e-3
    assert (init.accelerometer_bias - ACCELEROMETER_BIAS).norm() < 0.15
    assert 0.05 < init.accelerometer_rms < 0.5
    # The camera spline is T_target_cam in camera time: it reproduces the true camera poses.
    start, end = init.camera_spline.time_range
    assert start == pytest.approx(scene.t_cam[0].item()) and end >= scene.t_cam[-1].item()
    t = scene.t_cam[4:-4]
    world_cam = init.camera_spline.evaluate(t, derivatives=0).pose.detach()
    truth = scene.trajectory.evaluate(t + TIMESHIFT, derivatives=0).pose @ inverse_se3(T_CAM_IMU)
    assert (world_cam[:, :3, 3] - truth[:, :3, 3]).norm(dim=-1).max() < 8e-3  # 4.3 mm measured (5.3 over ten seeds)
    assert angle_deg(world_cam[:, :3, :3], truth[:, :3, :3]).max() < 0.6  # 0.30 deg (0.38)


def test_initialise_camera_imu_is_exact_on_exact_data():
    # Noise-free images and IMU, and no lever arm (which the initialisation does not model): all exact.
    cam_imu = T_CAM_IMU.clone()
    cam_imu[:3, 3] = 0.0
    exact = make_scene(cam_imu=cam_imu, imu_noise=False)
    init = initialise_camera_imu(
        exact.clean, make_camera(), exact.imu.t_s, exact.imu.gyroscope, exact.imu.accelerometer, knot_spacing_s=KNOT_SPACING
    )
    assert angle_deg(init.T_cam_imu[:3, :3], cam_imu[:3, :3]) < 1e-3
    assert abs(init.timeshift_cam_imu - TIMESHIFT) < 2e-5  # the golden-section tolerance is 1e-5 s
    assert direction_error_deg(init.gravity_world, GRAVITY) < 1e-2 and abs(init.gravity_world.norm().item() - 9.81) < 1e-3
    assert (init.gyroscope_bias - GYROSCOPE_BIAS).norm() < 1e-5 and (init.accelerometer_bias - ACCELEROMETER_BIAS).norm() < 1e-3


def test_initialise_camera_imu_needs_usable_frames(scene):
    few = TargetObservations(scene.t_cam, scene.noisy.pixels, scene.noisy.points_target, torch.zeros_like(scene.noisy.mask))
    few.mask[:3] = True
    with pytest.raises(InitialisationError, match="at least 4 frames with a usable target pose, got 3"):
        initialise_camera_imu(few, make_camera(), scene.imu.t_s, scene.imu.gyroscope, scene.imu.accelerometer, knot_spacing_s=KNOT_SPACING)
    with pytest.raises(InitialisationError, match="knot_spacing_s must be a positive number"):
        initialise_camera_imu(scene.noisy, make_camera(), scene.imu.t_s, scene.imu.gyroscope, scene.imu.accelerometer, knot_spacing_s=-1.0)


@pytest.mark.parametrize("batch", [(), (3,)], ids=["unbatched", "batched"])
def test_the_offset_search_lookup_equals_the_spline(batch):
    # The offset search reads the angular velocity by cubic Hermite interpolation; linear
    # interpolation on the same grid is 4e-4 of |w| off here (checked), the tolerance 1e-7.
    spline = SE3Spline.from_poses(random_walk_poses(60, step=0.2, seed=3, batch=batch), dt=0.05)
    begin, end = spline.time_range
    gen = torch.Generator().manual_seed(0)
    t = (begin + 0.1 + (end - begin - 0.2) * torch.rand(*(batch or (1,)), 500, generator=gen, dtype=torch.float64)).sort(-1).values
    start = torch.full(t.shape[:-1], 0.01, dtype=torch.float64)
    lookup = time_alignment._angular_velocity_lookup(spline, t, start, 0.05)
    offsets = torch.tensor([-0.04, 0.0, 0.0123, 0.06], dtype=torch.float64)[:, None].expand(4, *t.shape[:-1])
    shifted = t - offsets.unsqueeze(-1)
    with torch.no_grad():
        expected = spline.evaluate(shifted if batch else shifted[:, 0], derivatives=1).angular_velocity_body
    got = lookup(shifted if batch else shifted[:, 0])
    assert got.shape == expected.shape
    assert (got - expected).abs().max() <= 1e-7 * expected.abs().max()


def test_an_offset_beyond_the_searched_range_is_refused_not_answered():
    # The IMU clock 1.5 s after the camera's, beyond the default 0.5 s: the periodic motion's angular
    # speed also peaks inside the range (0.945 against 0.988 at the true lag), which came back as the
    # offset (-0.30 s, the rotation 173 deg off). Refused now; found with the range widened.
    from torchspline.sim import camera_imu_scenario

    s = camera_imu_scenario(duration_s=20.0, seed=0)
    truth = 0.007 + 1.5  # the simulated rig's timeshift_cam_imu, plus the shift
    readings = (s.imu_data.t_s + 1.5, s.imu_data.gyroscope, s.imu_data.accelerometer)
    with pytest.raises(InitialisationError, match=r"peaks at d = \+1\.5\d+ s .*widen max_offset_s"):
        initialise_camera_imu(s.observations, s.rig.camera, *readings, knot_spacing_s=0.4)
    found = initialise_camera_imu(s.observations, s.rig.camera, *readings, knot_spacing_s=0.4, max_offset_s=2.0)
    unshifted = initialise_camera_imu(s.observations, s.rig.camera, s.imu_data.t_s, *readings[1:], knot_spacing_s=0.4)
    # The start's own error (5.8 ms here, both ways; the joint refinement removes it), moved by 1.5 s.
    assert found.timeshift_cam_imu - 1.5 == pytest.approx(unshifted.timeshift_cam_imu, abs=1e-3)
    assert found.timeshift_cam_imu == pytest.approx(truth, abs=1e-2)
    rotation_error = log_so3(found.T_cam_imu[:3, :3].mT @ s.rig.T_cam_imu().detach()[:3, :3]).norm()
    assert float(rotation_error) < math.radians(2.0)


def test_readings_in_g_are_refused_by_the_gravity_they_give():
    # An accelerometer logged in g (a phone's habit): |g| of 1 at the right offset, refused, as a
    # wrong offset's rotation, whose gravity is off as well, would be.
    from torchspline.sim import camera_imu_scenario

    s = camera_imu_scenario(duration_s=20.0, seed=0)
    in_g = s.imu_data.accelerometer / 9.80665
    with pytest.raises(InitialisationError, match=r"expected gravity of about 9\.80665 m/s\^2 .*got 1\.0\d"):
        initialise_camera_imu(s.observations, s.rig.camera, s.imu_data.t_s, s.imu_data.gyroscope, in_g, knot_spacing_s=0.4)


@pytest.mark.parametrize("shift", [0.3, 8.0, 12.0, 15.0])
def test_offsets_longer_than_the_signals_are_found_within_max_offset_s(shift):
    # The lags were capped at the longer signal's span (10 s) instead of the distance of the far ends:
    # a 12 s offset came back as 7.0 s without a word, and 15 s as "peaks at the edge".
    t = torch.arange(0.0, 10.0, 0.005, dtype=F64)

    def signal(s: torch.Tensor) -> torch.Tensor:
        return torch.sin(1.3 * s) + 0.5 * torch.sin(3.7 * s + 0.4) + torch.exp(-((s - 4.0) ** 2) / 0.05)

    found = estimate_time_offset(t, signal(t), t + shift, signal(t), max_offset_s=20.0)
    assert found == pytest.approx(shift, abs=1e-3)


def test_slow_rotation_is_not_refused_for_a_chance_peak_over_half_the_overlap():
    # A 12 s recording turning slowly about all three axes (|w| 0.19-0.35 rad/s): its |w| correlated
    # 0.994 at -5.7 s, over half of the overlap, against 0.980 at the true 7 ms, and the "clearly better
    # peak beyond max_offset_s" rule refused it at any max_offset_s. Lags beyond the range now count
    # only with 80 % of the best inside lag's overlap. (The review's scenario; seed 0.)
    from torchspline.calibration import calibrate_camera_imu
    from torchspline.sim import euroc_like_imu, euroc_like_rig, grid_target

    gen = torch.Generator().manual_seed(0)
    dt, duration = 0.1, 12.0
    k = int(duration / dt) + 8
    t = torch.arange(k, dtype=F64) * dt
    freq = 0.4 + 0.6 * torch.rand(6, generator=gen, dtype=F64)
    phase = 2 * torch.pi * torch.rand(6, generator=gen, dtype=F64)
    wave = torch.sin(0.3 * freq * t.unsqueeze(-1) * 2.0 + phase)  # 0.3 of the simulator's speed
    world_cam = torch.eye(4, dtype=F64).repeat(k, 1, 1)
    world_cam[:, :3, 3] = torch.tensor([0.18, 0.21, -1.0], dtype=F64) + wave[:, :3] * torch.tensor([0.25, 0.2, 0.3], dtype=F64)
    world_cam[:, :3, :3] = exp_so3(wave[:, 3:] * torch.tensor([0.35, 0.35, 0.6], dtype=F64))
    rig = euroc_like_rig(rolling_shutter=False)
    T_cam_imu = rig.T_cam_imu().detach()
    trajectory = SE3Spline.from_poses(world_cam @ T_cam_imu, dt=dt, t0=-4 * dt)
    gravity = exp_so3(torch.tensor([0.15, -0.1, 0.0], dtype=F64)) @ torch.tensor([0.0, 0.0, -9.80665], dtype=F64)
    imu = euroc_like_imu(gravity)
    imu_data = simulate_imu(trajectory, imu, torch.arange(0.0, duration, 0.005, dtype=F64), noise=True, generator=gen)
    frames = torch.arange(0.05, duration - 0.05, 0.05, dtype=F64) - 0.007
    observations = simulate_target_observations(trajectory, rig, grid_target(6, 7, 0.06), frames, pixel_noise=0.3, generator=gen)
    assert float(imu_data.gyroscope.norm(dim=-1).max()) < 0.4  # slow indeed
    result = calibrate_camera_imu(imu_data, observations, rig.camera, imu.noise)
    assert abs(result.timeshift_cam_imu - 0.007) < 0.5e-3
    assert angle_deg(result.T_cam_imu[:3, :3], T_cam_imu[:3, :3]) < 0.3


@pytest.mark.parametrize("offset_s", [2.0, 3.0, 4.0])
def test_an_offset_of_a_third_of_the_recording_is_refused_naming_it(offset_s):
    # 12 s signals 2-4 s apart with max_offset_s = 0.5: the peak beyond is refused and named. The rule
    # that leaves low-overlap lags out (for slow motion's chance peaks) applies only where the best lag
    # inside already correlates well; without that, 4 s came back as 0.469 s without a word.
    generator = torch.Generator().manual_seed(0)
    freqs = torch.rand(20, generator=generator, dtype=F64) * 2 + 0.2
    phases = torch.rand(20, generator=generator, dtype=F64) * 6.28
    amplitudes = torch.rand(20, generator=generator, dtype=F64)

    def signal(t: torch.Tensor) -> torch.Tensor:
        return (amplitudes * torch.sin(freqs * t[:, None] * 6.28 + phases)).sum(-1)

    t = torch.arange(0, 12.0, 0.01, dtype=F64)
    with pytest.raises(InitialisationError, match=rf"peaks at d = \+{offset_s:.4f} s .*widen max_offset_s"):
        estimate_time_offset(t, signal(t), t, signal(t - offset_s), max_offset_s=0.5, resolution_s=1e-3)
    assert estimate_time_offset(t, signal(t), t, signal(t - offset_s), max_offset_s=5.0, resolution_s=1e-3) == pytest.approx(
        offset_s, abs=1e-3
    )


@pytest.mark.parametrize(("gap_start_s", "gap_end_s"), [(4.0, 16.0), (6.0, 12.0)])
def test_the_start_reads_the_camera_spline_only_between_frames_not_across_a_gap_of_them(gap_start_s, gap_end_s):
    # No frames from 4 to 16 s, or 6 to 12 s, of a 20 s recording: the camera spline there is held by no
    # pose, and the gyroscope and accelerometer had been compared with it (both starts refused: the
    # search's edge). Beyond the last frame before a gap the spline's angular velocity is an
    # extrapolation: 0.6 rad/s off (RMS) 0.05-0.2 s past it and 2.4 rad/s at 0.2-0.4 s, against 0.02
    # between frames (0.4 s knots). With only the IMU samples near frames, the 4-16 s start was rough
    # (65 ms, 4.1 deg) and the 6-12 s one still refused; now only times between frames at most a knot
    # interval apart count, in the correlation's camera signal and every fit: 6.9 ms and 0.20 deg, and
    # 7.2 ms and 0.12 deg, against the true 7 ms.
    from torchspline.sim import camera_imu_scenario

    s = camera_imu_scenario(duration_s=20.0, seed=0, rolling_shutter=False)
    seen = (s.observations.t_cam_s < gap_start_s) | (s.observations.t_cam_s > gap_end_s)
    imu = s.imu_data
    init = initialise_camera_imu(s.observations.select(seen), s.rig.camera, imu.t_s, imu.gyroscope, imu.accelerometer, knot_spacing_s=0.4)
    assert init.timeshift_cam_imu == pytest.approx(0.007, abs=0.005)
    rotation_error = log_so3(init.T_cam_imu[:3, :3].mT @ s.rig.T_cam_imu().detach()[:3, :3]).norm()
    assert float(rotation_error) < math.radians(1.0)
    assert float(init.gravity_world.norm()) == pytest.approx(9.80665, rel=0.02)
