"""Starting points of target-free fusion (torchspline.fusion): gravity from the IMU, attitude, triangulated landmarks."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from torchspline._preintegration import _queries, _samples
from torchspline.errors import ShapeError, TorchsplineError
from torchspline.fusion import (
    FusionInitialisationError,
    attitude_from_gravity,
    closed_form_initialisation,
    gravity_in_imu,
    initialise_recording,
    triangulate_tracks,
)
from torchspline.fusion.window import _earliest_rays, _magnitude_constrained, _ray_residuals, _WindowGeometry
from torchspline.imu import ConstantBias, ImuModel, ImuNoise
from torchspline.lie import exp_so3, log_so3
from torchspline.records import FeatureTracks, ImuMeasurements
from torchspline.residuals import InverseDepthReprojectionResidual
from torchspline.sim import simulate_imu
from torchspline.sim_tracks import tracks_scenario
from torchspline.spline import SE3Spline

F64 = torch.float64
UP = torch.tensor([0.0, 0.0, 1.0], dtype=F64)


@pytest.fixture(scope="module")
def scenario():
    return tracks_scenario(duration_s=2.0, landmarks=250, seed=4)


def angle_between(a: torch.Tensor, b: torch.Tensor) -> float:
    return math.acos(float((a / a.norm() * b / b.norm()).sum().clamp(-1.0, 1.0)))


def test_gravity_of_a_static_imu_is_its_tilt():
    attitude = exp_so3(torch.tensor([0.4, -0.3, 1.2], dtype=F64))
    pose = torch.eye(4, dtype=F64)
    pose[:3, :3] = attitude
    still = SE3Spline.from_poses(pose.expand(8, 4, 4).clone(), dt=0.5, t0=-1.0)
    imu = ImuModel(
        ImuNoise(2.0e-3, 3.0e-3, 1.7e-4, 2.0e-5, 200.0),
        gyroscope_bias=ConstantBias(torch.tensor([0.004, -0.006, 0.003], dtype=F64)),
        accelerometer_bias=ConstantBias(torch.tensor([-0.05, 0.08, 0.1], dtype=F64)),
    )
    samples = simulate_imu(still, imu, torch.arange(0.0, 1.0, 0.005, dtype=F64), noise=True, generator=torch.Generator().manual_seed(0))
    gravity = gravity_in_imu(samples, window_s=1.0)
    truth = attitude.T @ imu.gravity().detach()
    # Only the accelerometer bias (0.14 m/s^2) and its noise stand between them.
    assert (gravity - truth).norm() < 0.2 and angle_between(gravity, truth) < 0.02
    R_world_imu = attitude_from_gravity(gravity)
    assert angle_between(R_world_imu.T @ UP, attitude.T @ UP) < 0.02


def test_gravity_of_a_handheld_rig_is_off_by_its_mean_acceleration(scenario):
    bias = scenario.imu.gyroscope_bias.value.detach()
    t_imu = scenario.imu_data.t_s
    for start in (0.0, 1.0):
        gravity = gravity_in_imu(scenario.imu_data, window_s=1.0, start_s=start, gyroscope_bias=bias)
        window = t_imu[(t_imu >= start) & (t_imu <= start + 1.0)]
        with torch.no_grad():
            ends = scenario.trajectory.evaluate(window[[0, -1]], derivatives=1)
        mean_acceleration = (ends.velocity_world[1] - ends.velocity_world[0]) / (window[-1] - window[0])
        R_world_imu = ends.pose[0, :3, :3]
        # The rotated average is R^T (mean acceleration - g): gravity exactly, but for the motion's mean.
        expected = -R_world_imu.T @ (mean_acceleration - scenario.imu.gravity().detach())
        assert (gravity - expected).norm() < 0.2  # the accelerometer bias (0.14 m/s^2) and noise
        tilt = angle_between(-gravity, R_world_imu.T @ UP)
        assert tilt < 0.25 and tilt == pytest.approx(angle_between(-expected, R_world_imu.T @ UP), abs=0.02)


def test_gravity_rejects_short_windows_and_batches():
    t = torch.tensor([0.0, 0.005, 0.01], dtype=F64)
    samples = ImuMeasurements(t, torch.zeros(3, 3, dtype=F64), torch.zeros(3, 3, dtype=F64))
    with pytest.raises(FusionInitialisationError, match="expected at least 2 IMU samples"):
        gravity_in_imu(samples, window_s=0.001)
    with pytest.raises(ValueError, match="window_s must be a positive number of seconds"):
        gravity_in_imu(samples, window_s=0.0)
    batched = ImuMeasurements(t.expand(2, 3), torch.zeros(2, 3, 3, dtype=F64), torch.zeros(2, 3, 3, dtype=F64))
    with pytest.raises(ShapeError, match=r"imu.t_s must have shape \(M,\)"):
        gravity_in_imu(batched)


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_attitude_from_gravity_levels_any_gravity(batch):
    gravity = torch.randn(*batch, 3, generator=torch.Generator().manual_seed(3), dtype=F64) * 4.0
    R_world_imu = attitude_from_gravity(gravity)
    assert R_world_imu.shape == (*batch, 3, 3)
    assert torch.allclose(R_world_imu @ R_world_imu.transpose(-1, -2), torch.eye(3, dtype=F64).expand_as(R_world_imu), atol=1e-12)
    levelled = (R_world_imu @ gravity.unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(levelled[..., :2], torch.zeros_like(levelled[..., :2]), atol=1e-12)
    assert torch.allclose(levelled[..., 2], -gravity.norm(dim=-1), atol=1e-12)
    # The smallest rotation: it leaves the axis perpendicular to up and gravity alone, so no yaw.
    axis = torch.cross(-gravity, UP.expand_as(gravity), dim=-1)
    assert torch.allclose((R_world_imu @ axis.unsqueeze(-1)).squeeze(-1), axis, atol=1e-10)


def test_attitude_from_gravity_at_the_poles():
    assert torch.allclose(attitude_from_gravity(torch.tensor([0.0, 0.0, -9.8], dtype=F64)), torch.eye(3, dtype=F64))
    upside_down = attitude_from_gravity(torch.tensor([0.0, 0.0, 9.8], dtype=F64))
    assert torch.allclose(upside_down @ torch.tensor([0.0, 0.0, 9.8], dtype=F64), torch.tensor([0.0, 0.0, -9.8], dtype=F64), atol=1e-12)
    nearly = attitude_from_gravity(torch.tensor([1e-14, 0.0, 9.8], dtype=F64))
    assert torch.isfinite(nearly).all()
    with pytest.raises(ShapeError, match="finite and non-zero"):
        attitude_from_gravity(torch.zeros(3, dtype=F64))


def test_triangulation_of_exact_tracks_is_exact(scenario):
    obs = scenario.observations
    exact = FeatureTracks(obs.t_cam_s, scenario.true_pixels, obs.landmark, obs.reference_t_cam_s, scenario.true_reference_pixels)
    found = triangulate_tracks(scenario.trajectory, scenario.rig, exact)
    truth = scenario.landmarks_world[scenario.track_landmark]
    assert found.valid.float().mean() > 0.8
    assert (found.points_world - truth)[found.valid].abs().max() < 1e-6
    true_inverse_depth = scenario.true_inverse_depth()
    assert torch.allclose(found.inverse_depth[found.valid], true_inverse_depth[found.valid], rtol=1e-8)
    assert bool((found.parallax_rad[~found.valid] < math.radians(1.0)).all()) and bool((found.inverse_depth[~found.valid] == 0).all())


def test_triangulation_needs_the_minimum_depth_in_every_camera_not_only_the_reference(scenario):
    # Depths by hand: each observation's landmark in its camera, T_cam_imu T_world_imu(t_exposure)^-1 x.
    obs = scenario.observations
    exact = FeatureTracks(obs.t_cam_s, scenario.true_pixels, obs.landmark, obs.reference_t_cam_s, scenario.true_reference_pixels)
    found = triangulate_tracks(scenario.trajectory, scenario.rig, exact)
    rig, points = scenario.rig, found.points_world

    def depths(t_cam: torch.Tensor, pixels: torch.Tensor, which: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            world_imu = scenario.trajectory.evaluate(rig.exposure_time(t_cam, pixels[:, 1]), derivatives=0).pose
            cam_world = rig.T_cam_imu().to(F64) @ torch.linalg.inv(world_imu)
        return (cam_world[:, 2, :3] * points[which]).sum(-1) + cam_world[:, 2, 3]

    count = len(points)
    reference = depths(exact.reference_t_cam_s, exact.reference_pixels, torch.arange(count))
    nearest = reference.clone().scatter_reduce(0, obs.landmark, depths(obs.t_cam_s, exact.pixels, obs.landmark), "amin")
    # A depth between a track's reference depth and its nearest camera's, for a track seen much nearer elsewhere.
    gap = torch.where(found.valid, reference - nearest, torch.zeros_like(reference))
    track = int(gap.argmax())
    assert float(gap[track]) > 0.05
    limit = float(nearest[track] + reference[track]) / 2
    limited = triangulate_tracks(scenario.trajectory, rig, exact, min_depth_m=limit)
    assert not bool(limited.valid[track])
    assert torch.equal(limited.valid, found.valid & (nearest >= limit))


def test_triangulation_of_noisy_tracks_fits_them(scenario):
    obs = scenario.observations
    found = triangulate_tracks(scenario.trajectory, scenario.rig, obs)
    error = (found.points_world - scenario.landmarks_world[scenario.track_landmark]).norm(dim=-1)[found.valid]
    assert error.median() < 0.1  # landmarks 1.4-7 m away, 0.5 px noise
    keep = found.valid[obs.landmark]
    with torch.no_grad():
        at_truth = InverseDepthReprojectionResidual(scenario.rig, scenario.true_inverse_depth(), sigma_px=0.5)(scenario.trajectory, obs)
        at_estimate = InverseDepthReprojectionResidual(scenario.rig, found.inverse_depth, sigma_px=0.5)(scenario.trajectory, obs)
    assert at_estimate[keep].pow(2).mean() < 1.05 * at_truth[keep].pow(2).mean()


def test_triangulation_from_the_first_frames_only(scenario):
    obs = scenario.observations
    early = FeatureTracks(obs.t_cam_s, obs.pixels, obs.landmark, obs.reference_t_cam_s, obs.reference_pixels, mask=obs.t_cam_s <= 0.5)
    found = triangulate_tracks(scenario.trajectory, scenario.rig, early)
    later = obs.reference_t_cam_s > 0.5
    assert not bool(found.valid[later].any()) and bool(found.valid[~later].any())
    assert bool((found.parallax_rad[later] == 0).all()) and torch.isfinite(found.points_world).all()


def test_triangulation_without_parallax_is_invalid_and_finite(scenario):
    obs = scenario.observations
    # Every observation repeats its reference: one ray per track, twice.
    repeated = FeatureTracks(
        obs.reference_t_cam_s, obs.reference_pixels, torch.arange(len(obs.reference_t_cam_s)), obs.reference_t_cam_s, obs.reference_pixels
    )
    found = triangulate_tracks(scenario.trajectory, scenario.rig, repeated, fallback_inverse_depth=0.2)
    assert not bool(found.valid.any()) and bool((found.inverse_depth == 0.2).all()) and torch.isfinite(found.points_world).all()
    batched = FeatureTracks(
        obs.t_cam_s[None], obs.pixels[None], obs.landmark[None], obs.reference_t_cam_s[None], obs.reference_pixels[None]
    )
    with pytest.raises(ShapeError, match="unbatched"):
        triangulate_tracks(scenario.trajectory, scenario.rig, batched)


def test_gravity_uses_only_unmasked_samples():
    t = torch.arange(0.0, 0.5, 0.005, dtype=F64)
    accelerometer = torch.tensor([0.0, 0.0, 9.8], dtype=F64).repeat(len(t), 1)
    accelerometer[::2] = torch.tensor([100.0, 0.0, 0.0], dtype=F64)  # corrupt samples, masked out
    samples = ImuMeasurements(t, torch.zeros(len(t), 3, dtype=F64), accelerometer, mask=torch.arange(len(t)) % 2 == 1)
    assert torch.allclose(gravity_in_imu(samples), torch.tensor([0.0, 0.0, -9.8], dtype=F64))


# closed_form_initialisation: a window's motion, gravity and landmarks from the IMU and tracks alone.


@pytest.fixture(scope="module", params=[True, False], ids=["rolling", "global"])
def noisy_scenario(request):
    return tracks_scenario(duration_s=4.0, rolling_shutter=request.param, pixel_noise_px=0.5, seed=0)


@pytest.fixture(scope="module")
def exact_scenario():
    return tracks_scenario(duration_s=4.0, rolling_shutter=True, pixel_noise_px=0.0, imu_noise=False, seed=0)


def window_errors(scenario, found) -> dict[str, float]:
    """Gauge-free errors: motion in the IMU frame at the window's first sample, p_0k = R_w0ᵀ (p_k - p_0)."""
    with torch.no_grad():
        truth = scenario.trajectory.evaluate(found.t_s, derivatives=1)
    R_w0, p_w0 = truth.pose[0, :3, :3], truth.pose[0, :3, 3]
    R_ws = found.T_world_imu[0, :3, :3]  # the estimate's start frame in its world
    position = (found.T_world_imu[:, :3, 3] @ R_ws - (truth.pose[:, :3, 3] - p_w0) @ R_w0).norm(dim=-1)
    velocity = (found.velocity_world @ R_ws - truth.velocity_world @ R_w0).norm(dim=-1)
    rotation = torch.linalg.matrix_norm(R_ws.T @ found.T_world_imu[:, :3, :3] - R_w0.T @ truth.pose[:, :3, :3])
    landmarks = scenario.landmarks_world[scenario.track_landmark[found.track_ids]]
    landmark = (found.landmarks_world @ R_ws - (landmarks - p_w0) @ R_w0).norm(dim=-1)
    gravity_true = R_w0.T @ scenario.imu.gravity().detach()
    return {
        "gravity_rad": angle_between(found.gravity_start, gravity_true),
        "free_gravity_rad": angle_between(found.unconstrained_gravity_start, gravity_true),
        "gravity_norm": float(found.unconstrained_gravity_start.norm()),
        "position_m": float(position.max()),
        "velocity_mps": float(velocity.max()),
        "rotation": float(rotation.max()),
        "landmark_median_m": float(landmark.median()),
    }


@pytest.mark.parametrize("window", [(0.5, 2.5), (1.5, 3.5)], ids=["early", "middle"])
def test_closed_form_initialisation_recovers_the_window(noisy_scenario, window):
    scenario = noisy_scenario
    found = closed_form_initialisation(scenario.imu_data, scenario.observations, scenario.rig, t_start_s=window[0], t_end_s=window[1])
    errors = window_errors(scenario, found)
    # Measured (seed 0, both shutters, both windows): gravity 0.09-0.16 deg, |g| within 0.7 %, positions
    # 1.1-1.8 cm and velocities 1.2-4.5 cm/s at worst over the window, biases to 1 mrad/s and 0.03 m/s².
    assert errors["gravity_rad"] < math.radians(2.0) and errors["free_gravity_rad"] < math.radians(2.0)
    assert errors["gravity_norm"] == pytest.approx(9.80665, rel=0.03)
    assert errors["position_m"] < 0.04 and errors["velocity_mps"] < 0.06 and errors["rotation"] < 0.01
    assert errors["landmark_median_m"] < 0.1
    assert (found.gyroscope_bias - scenario.imu.gyroscope_bias.value.detach()).norm() < 0.002
    assert (found.accelerometer_bias - scenario.imu.accelerometer_bias.value.detach()).norm() < 0.06
    # The gauge: z-up world with gravity (0, 0, -|g|), origin at the first sample; 0.5 px of noise.
    assert float(found.gravity_start.norm()) == pytest.approx(9.80665, rel=1e-9)
    levelled = found.T_world_imu[0, :3, :3] @ found.gravity_start
    assert torch.allclose(levelled, torch.tensor([0.0, 0.0, -9.80665], dtype=F64), atol=1e-9)
    assert bool((found.T_world_imu[0, :3, 3] == 0).all()) and found.T_world_imu.shape == (len(found.t_s), 4, 4)
    assert found.t_s[0] >= window[0] and found.t_s[-1] <= window[1] and len(found.track_ids) == 150
    assert 0.5 / 460 < found.residual_rms_rad < 2.0 / 460


def test_earliest_rays_are_the_first_in_time_and_then_in_index():
    # Tracks 0 and 2 have two rays at their earliest time (a reference and its observation): the lower
    # index; track 1 has none; track 3 one.
    track = torch.tensor([2, 0, 2, 0, 0, 3, 2])
    t_ray = torch.tensor([0.5, 0.3, 0.2, 0.1, 0.1, 0.9, 0.2], dtype=F64)
    assert _earliest_rays(track, t_ray, 4).tolist() == [3, -1, 2, 5]
    shuffled = torch.randperm(len(track), generator=torch.Generator().manual_seed(0))
    first = _earliest_rays(track[shuffled], t_ray[shuffled], 4)
    assert t_ray[shuffled][first[[0, 2, 3]]].tolist() == [0.1, 0.2, 0.9]


@pytest.mark.parametrize("linear", [False, True], ids=["angular", "linear"])
def test_ray_residuals_gyroscope_jacobian_equals_central_differences(linear):
    # The closed form's gyroscope-bias columns: the rays turn and the centres move (a lever arm of
    # decimetres, so that both show) as the re-integration with a shifted bias moves them.
    gen = torch.Generator().manual_seed(8)
    t = torch.cumsum(0.004 + 0.001 * torch.rand(250, generator=gen, dtype=F64), 0)
    gyroscope, accelerometer = torch.randn(250, 3, generator=gen, dtype=F64), 3 * torch.randn(250, 3, generator=gen, dtype=F64)
    ray_imu = torch.randn(40, 3, 1, generator=gen, dtype=F64) + torch.tensor([[0.0], [0.0], [2.0]], dtype=F64)
    geometry = _WindowGeometry(_samples(t), gyroscope, accelerometer, ray_imu, torch.tensor([0.2, -0.1, 0.3], dtype=F64))
    rays = torch.arange(40)
    queries = _queries(t, t[0] + (t[-1] - t[0]) * torch.rand(40, generator=gen, dtype=F64))
    target = torch.randn(40, 3, generator=gen, dtype=F64) + 4.0
    weight = 0.5 + torch.rand(40, generator=gen, dtype=F64) if linear else None
    bias = torch.tensor([0.02, -0.01, 0.03, 0.1, 0.0, -0.2], dtype=F64)
    residual, _, _, jacobian = _ray_residuals(geometry, rays, queries, bias, target, weight, gyroscope_jacobian=True)
    assert _ray_residuals(geometry, rays, queries, bias, target, weight)[3] is None
    step = 1e-6
    for i in range(3):
        shift = torch.zeros(6, dtype=F64)
        shift[i] = step
        plus = _ray_residuals(geometry, rays, queries, bias + shift, target, weight)[0]
        minus = _ray_residuals(geometry, rays, queries, bias - shift, target, weight)[0]
        torch.testing.assert_close(jacobian[..., i], (plus - minus) / (2 * step), rtol=1e-6, atol=1e-9)
    assert float(jacobian.abs().max()) > 0.1


def test_the_window_geometry_integrates_again_only_for_new_biases_or_rays():
    # at() hands back its last results for the same biases (by value) and the same rays and queries (the
    # same objects), and integrates again otherwise: the same values as a geometry without a past.
    gen = torch.Generator().manual_seed(9)
    t = torch.cumsum(0.004 + 0.001 * torch.rand(120, generator=gen, dtype=F64), 0)
    parts = (_samples(t), torch.randn(120, 3, generator=gen, dtype=F64), torch.randn(120, 3, generator=gen, dtype=F64))
    parts += (torch.randn(30, 3, 1, generator=gen, dtype=F64), torch.tensor([0.2, -0.1, 0.3], dtype=F64))
    geometry = _WindowGeometry(*parts)
    rays, queries = torch.arange(30), _queries(t, t[0] + (t[-1] - t[0]) * torch.rand(30, generator=gen, dtype=F64))
    bias = torch.tensor([0.02, -0.01, 0.03, 0.1, 0.0, -0.2], dtype=F64)
    first = geometry.at(bias, rays, queries)
    assert geometry.at(bias.clone(), rays, queries) is first
    for other_bias, other_rays in [(bias + 1e-3, rays), (bias, rays.clone())]:
        again = geometry.at(other_bias, other_rays, queries)
        fresh = _WindowGeometry(*parts).at(other_bias, other_rays, queries)
        assert again is not first
        for got, expected in zip([*again[:3], *again[3]], [*fresh[:3], *fresh[3]]):
            assert torch.equal(got, expected)


def test_closed_form_initialisation_does_not_depend_on_the_thread_count():
    # Each track's earliest ray was an indexed assignment with repeated indices, whose winning write
    # the threads decided: on one thread and on two another ray, another parallax, other tracks chosen
    # and a window 1.6 mm apart; the initialisation then differed from run to run.
    scenario = tracks_scenario(duration_s=6.0, rolling_shutter=True, seed=0)
    data = (scenario.imu_data, scenario.observations, scenario.rig)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = closed_form_initialisation(*data, t_start_s=3.945, t_end_s=5.945)
        torch.set_num_threads(2)
        two = closed_form_initialisation(*data, t_start_s=3.945, t_end_s=5.945)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one.track_ids, two.track_ids)
    torch.testing.assert_close(one.T_world_imu, two.T_world_imu, rtol=0, atol=1e-9)


def test_closed_form_initialisation_with_biases_held_at_zero(noisy_scenario):
    scenario = noisy_scenario
    data = (scenario.imu_data, scenario.observations, scenario.rig)
    held = closed_form_initialisation(*data, t_start_s=0.5, t_end_s=2.5, estimate_gyroscope_bias=False, estimate_accelerometer_bias=False)
    errors = window_errors(scenario, held)
    # Uncorrected biases (5-7 mrad/s, 0.14 m/s²) cost 10-11 cm and 16-19 cm/s here (up to 50 cm on
    # other seeds); gravity and its magnitude stay good (0.7-0.9 deg, 0.3 %).
    assert errors["gravity_rad"] < math.radians(2.0) and errors["gravity_norm"] == pytest.approx(9.80665, rel=0.03)
    assert errors["position_m"] < 0.2 and errors["velocity_mps"] < 0.3
    assert bool((held.gyroscope_bias == 0).all()) and bool((held.accelerometer_bias == 0).all())
    estimated = window_errors(scenario, closed_form_initialisation(*data, t_start_s=0.5, t_end_s=2.5))
    assert estimated["position_m"] < errors["position_m"] / 3 and estimated["velocity_mps"] < errors["velocity_mps"] / 2


def test_closed_form_initialisation_is_exact_on_exact_data(exact_scenario):
    """Exactness: noise-free pixels and IMU; the true biases given (and, apart, estimated from zero)."""
    scenario = exact_scenario
    data = (scenario.imu_data, scenario.observations, scenario.rig)
    biases = {
        "gyroscope_bias": scenario.imu.gyroscope_bias.value.detach(),
        "accelerometer_bias": scenario.imu.accelerometer_bias.value.detach(),
    }
    given = closed_form_initialisation(
        *data, t_start_s=0.5, t_end_s=2.5, **biases, estimate_gyroscope_bias=False, estimate_accelerometer_bias=False
    )
    errors = window_errors(scenario, given)
    # Measured: 18 µm and 46 µm/s, the 4th-order integration of a 200 Hz IMU on a cubic spline's motion.
    assert errors["position_m"] < 1e-4 and errors["velocity_mps"] < 2e-4 and errors["rotation"] < 1e-7
    assert errors["free_gravity_rad"] < 1e-5 and errors["landmark_median_m"] < 1e-4 and given.residual_rms_rad < 1e-5
    assert float(given.unconstrained_gravity_start.norm()) == pytest.approx(9.80665, rel=1e-5)
    found = closed_form_initialisation(*data, t_start_s=1.5, t_end_s=3.5)
    errors = window_errors(scenario, found)
    assert errors["position_m"] < 2e-4 and errors["velocity_mps"] < 2e-4 and errors["free_gravity_rad"] < 1e-4
    assert (found.gyroscope_bias - biases["gyroscope_bias"]).abs().max() < 1e-5
    assert (found.accelerometer_bias - biases["accelerometer_bias"]).abs().max() < 1e-3


def test_closed_form_initialisation_fails_loudly(exact_scenario):
    scenario = exact_scenario
    obs = scenario.observations
    few = FeatureTracks(obs.t_cam_s, obs.pixels, obs.landmark, obs.reference_t_cam_s, obs.reference_pixels, mask=obs.landmark < 8)
    # The references of the other tracks still give one ray each: not a track.
    with pytest.raises(FusionInitialisationError, match="expected at least 10 tracks"):
        closed_form_initialisation(scenario.imu_data, few, scenario.rig, t_start_s=0.0, t_end_s=2.0)
    with pytest.raises(FusionInitialisationError, match="expected at least 8 IMU samples"):
        closed_form_initialisation(scenario.imu_data, obs, scenario.rig, t_start_s=1.0, t_end_s=1.02)
    with pytest.raises(ValueError, match="t_end_s must be after t_start_s"):
        closed_form_initialisation(scenario.imu_data, obs, scenario.rig, t_start_s=1.0, t_end_s=1.0)
    with pytest.raises(ShapeError, match="gyroscope_bias"):
        closed_form_initialisation(
            scenario.imu_data, obs, scenario.rig, t_start_s=0.5, t_end_s=2.5, gyroscope_bias=torch.zeros(2, dtype=F64)
        )


# initialise_recording: chained windows over a whole recording, against the truth by ATE.


def _chain_ate_m(found, scenario) -> float:
    """The initialisation's positions every 50 ms against the truth after an SE(3) alignment (m), its
    trajectory checked to reach the recording's end."""
    from torchspline.metrics import align_positions

    start, end = found.trajectory.time_range
    assert end > float(scenario.imu_data.t_s[-1]) - 0.1
    t = torch.arange(start, end, 0.05, dtype=F64)
    with torch.no_grad():
        estimate = found.trajectory.evaluate(t, derivatives=0).pose[:, :3, 3]
        truth = scenario.trajectory.evaluate(t, derivatives=0).pose[:, :3, 3]
    return align_positions(estimate, truth).rms_m


def test_initialise_recording_chains_windows_within_centimetres():
    scenario = tracks_scenario(duration_s=6.0, rolling_shutter=True, seed=0)
    found = initialise_recording(scenario.imu_data, scenario.observations, scenario.rig)
    # Windows at 0.3, 1.8 and 3.3 s, and one ending 0.05 s before the last IMU sample (its first sample at 3.95 s) so the tail is covered.
    assert [round(float(w.t_s[0]), 3) for w in found.windows] == [0.3, 1.8, 3.3, 3.95]
    # Measured 7.8 mm here (13.7 mm on 20 s, but 115 mm on 20 s with seed 1); nothing from the truth.
    assert _chain_ate_m(found, scenario) < 0.03
    assert (found.accelerometer_bias - scenario.imu.accelerometer_bias.value.detach()).norm() < 0.1
    with pytest.raises(TorchsplineError, match="step_s must be in"):
        initialise_recording(scenario.imu_data, scenario.observations, scenario.rig, step_s=3.0)


def test_a_window_that_fails_the_residual_check_lends_no_biases():
    # 20 % wrong matches, 3 s: the second window's free-bias solve fails the residual check (14 mrad)
    # with an accelerometer bias of (-7.6, -10.6, -3.8) m/s^2; the propagated window must hold the
    # first window's biases, not the "median" of both (which was the failed one's: 8 m off, the
    # fusion 1.8 m off).
    from torchspline.fusion import consistent_observations

    scenario = tracks_scenario(duration_s=3.0, seed=0, landmarks=250, outlier_fraction=0.2)
    keep = consistent_observations(scenario.imu_data, scenario.observations, scenario.rig)
    found = initialise_recording(scenario.imu_data, dataclasses.replace(scenario.observations, mask=keep), scenario.rig)
    assert found.status == ["solved", "propagated"]  # the case this test is about
    assert torch.equal(found.windows[1].accelerometer_bias, found.windows[0].accelerometer_bias)
    assert (found.accelerometer_bias - scenario.imu.accelerometer_bias.value.detach()).norm() < 0.1
    assert _chain_ate_m(found, scenario) < 0.05  # measured 22 mm


def test_no_solvable_window_says_why():
    # Tracks 10 s after the IMU: the error gives both time ranges and the first window's own reason.
    scenario = tracks_scenario(duration_s=3.0, seed=0)
    observations = scenario.observations
    later = dataclasses.replace(observations, t_cam_s=observations.t_cam_s + 10.0, reference_t_cam_s=observations.reference_t_cam_s + 10.0)
    expected = r"IMU 0\.\d+-2\.\d+ s, tracks 10\.\d+-1\d\.\d+ s\); the first window's reason: 0\.300 s: expected at least"
    with pytest.raises(FusionInitialisationError, match=expected):
        initialise_recording(scenario.imu_data, later, scenario.rig)


def test_initialise_recording_propagates_a_window_it_cannot_solve():
    # The view lost for 2 s (no observation in [1.8, 3.8] s): the window at 1.8 s has no tracks, with its
    # own biases or the others' median, so the IMU is integrated from the chain's state at 1.8 s and the
    # chain goes on past it.
    scenario = tracks_scenario(duration_s=6.0, rolling_shutter=True, seed=0)
    tracks = scenario.observations
    lost = (tracks.t_cam_s >= 1.8) & (tracks.t_cam_s <= 3.8)
    blind = dataclasses.replace(tracks, mask=~lost)
    found = initialise_recording(scenario.imu_data, blind, scenario.rig)
    assert found.status == ["solved", "propagated", "solved", "solved"]
    before, propagated = found.windows[:2]
    assert propagated.observations_used == 0 and len(propagated.track_ids) == 0
    # It starts with the chain's velocity there (in the IMU frame: the worlds differ by a rigid motion).
    at = int(torch.searchsorted(before.t_s, propagated.t_s[0]))
    v_before = before.T_world_imu[at, :3, :3].T @ before.velocity_world[at]
    v_start = propagated.T_world_imu[0, :3, :3].T @ propagated.velocity_world[0]
    assert torch.allclose(v_start, v_before, atol=1e-9)
    # Its rotation is the gyroscope's: the rotation over the window matches the truth's to a few mrad.
    with torch.no_grad():
        truth = scenario.trajectory.evaluate(propagated.t_s[[0, -1]], derivatives=0).pose[:, :3, :3]
    relative_truth = truth[0].T @ truth[1]
    relative_held = propagated.T_world_imu[0, :3, :3].T @ propagated.T_world_imu[-1, :3, :3]
    assert log_so3(relative_truth.T @ relative_held).norm() < 5e-3
    # The chain against the truth: measured 187 mm (the first window's attitude is 40 mrad off the
    # vertical at 1.8 s, which the integration turns into 0.4 m/s^2); holding the window still, as
    # before, left 599 mm (the rig moves 1.5 m in those 2 s).
    assert _chain_ate_m(found, scenario) < 0.3
    # The last window (from 3.95 s) sees what it sees in the full recording, and is solved the same.
    full = initialise_recording(scenario.imu_data, tracks, scenario.rig)
    assert full.status == ["solved"] * 4
    assert torch.allclose(found.windows[3].T_world_imu, full.windows[3].T_world_imu)


def test_initialise_recording_holds_a_first_window_it_cannot_solve_still():
    # No chain to integrate from: the view lost over the first window leaves it held still.
    scenario = tracks_scenario(duration_s=6.0, rolling_shutter=True, seed=0)
    tracks = scenario.observations
    blind = dataclasses.replace(tracks, mask=tracks.t_cam_s > 2.3)
    found = initialise_recording(scenario.imu_data, blind, scenario.rig)
    assert found.status[0] == "held still"
    held = found.windows[0]
    assert held.observations_used == 0 and bool((held.velocity_world == 0).all())
    assert bool((held.T_world_imu[:, :3, 3] == 0).all())


def test_a_window_continues_the_chain_with_its_velocity_held_or_by_the_imu():
    from torchspline.fusion.recording import _Chain, _continued

    scenario = tracks_scenario(duration_s=6.0, rolling_shutter=True, seed=0)
    tracks = scenario.observations
    first = closed_form_initialisation(scenario.imu_data, tracks, scenario.rig, t_start_s=0.3, t_end_s=2.3)
    chain = _Chain.start(first, 9.80665)
    biases = torch.cat([first.gyroscope_bias, first.accelerometer_bias])
    limits = dict(max_residual_rad=0.01, max_overlap_m=0.05)
    state, window = _continued(scenario.imu_data, tracks, scenario.rig, chain, 1.8, 3.8, biases, 9.80665, **limits)
    assert state == "velocity held" and window.observations_used > 0
    at = int(torch.searchsorted(first.t_s, window.t_s[0]))
    v_chain = first.T_world_imu[at, :3, :3].T @ first.velocity_world[at]
    assert torch.allclose(window.T_world_imu[0, :3, :3].T @ window.velocity_world[0], v_chain, atol=1e-6)
    assert chain.overlap_m(window) <= 0.05
    joined = chain.joined(window)
    assert torch.equal(joined.t_s[joined.t_s < 1.8], first.t_s[first.t_s < 1.8]) and joined.t_s[-1] == window.t_s[-1]
    # No tracks in the window: the IMU alone, from the chain's velocity.
    blind = dataclasses.replace(tracks, mask=(tracks.t_cam_s < 1.8) | (tracks.t_cam_s > 3.8))
    state, window = _continued(scenario.imu_data, blind, scenario.rig, chain, 1.8, 3.8, biases, 9.80665, **limits)
    assert state == "propagated" and window.observations_used == 0
    assert torch.allclose(window.T_world_imu[0, :3, :3].T @ window.velocity_world[0], v_chain, atol=1e-9)


def test_propagated_window_follows_the_imu_from_the_true_state():
    from torchspline.fusion.recording import _propagated

    scenario = tracks_scenario(duration_s=6.0, rolling_shutter=True, seed=0)
    biases = torch.cat([scenario.imu.gyroscope_bias.value.detach(), scenario.imu.accelerometer_bias.value.detach()]).to(F64)
    with torch.no_grad():
        start = scenario.trajectory.evaluate(torch.tensor([1.8], dtype=F64), derivatives=1)
    window = _propagated(scenario.imu_data, 1.8, 3.8, biases, start.pose[0, :3, :3], start.velocity_world[0], 9.80665)
    with torch.no_grad():
        truth = scenario.trajectory.evaluate(window.t_s, derivatives=1)
    # Measured 6.7 mm and 3e-4 over the 2 s (the IMU's noise): a sign or frame slip costs metres.
    moved = truth.pose[:, :3, 3] - truth.pose[0, :3, 3]
    assert float((window.T_world_imu[:, :3, 3] - moved).norm(dim=-1).max()) < 0.02
    assert float((window.T_world_imu[:, :3, :3] - truth.pose[:, :3, :3]).abs().max()) < 1e-3
    assert float((window.velocity_world - truth.velocity_world).norm(dim=-1).max()) < 0.02


def test_closed_form_holds_a_given_start_velocity():
    scenario = tracks_scenario(duration_s=6.0, rolling_shutter=True, seed=0)
    with torch.no_grad():
        start = scenario.trajectory.evaluate(torch.tensor([1.8], dtype=F64), derivatives=1)
    true_velocity = start.pose[0, :3, :3].T @ start.velocity_world[0]  # in the IMU frame at 1.8 s

    def solve(velocity):
        return closed_form_initialisation(
            scenario.imu_data, scenario.observations, scenario.rig, t_start_s=1.8, t_end_s=3.8, velocity_start=velocity
        )

    def start_velocity(window):
        return window.T_world_imu[0, :3, :3].T @ window.velocity_world[0]

    free = solve(None)
    for shift in (0.0, 0.1):
        given = true_velocity + shift
        held = solve(given)
        # Held to 2e-10 (1.9e-8 shifted); the free solve's own estimate is 0.032 m/s off the truth.
        assert float((start_velocity(held) - given).norm()) < 1e-6
        # The true velocity fits the rays as well as the free solve (1.413 against 1.413 mrad); a wrong
        # one, held, worse (1.83 mrad).
        if shift == 0.0:
            assert held.residual_rms_rad == pytest.approx(free.residual_rms_rad, rel=1e-2)
        else:
            assert held.residual_rms_rad > 1.2 * free.residual_rms_rad
    assert float((start_velocity(free) - true_velocity).norm()) > 0.01
    with pytest.raises(ShapeError, match=r"velocity_start must have shape \(3,\)"):
        solve(torch.zeros(2, dtype=F64))


def test_rays_of_a_rig_at_rest_agree_once_the_gyroscope_bias_is_taken_out():
    from torchspline.fusion.recording import _still_rms_rad
    from torchspline.sim import euroc_like_rig

    rig = euroc_like_rig(rolling_shutter=False)
    t = torch.arange(0.0, 2.0, 0.005, dtype=F64)
    turning = torch.tensor([0.0, 0.0, 0.1], dtype=F64).expand(len(t), 3)
    imu = ImuMeasurements(t, turning.clone(), torch.tensor([0.0, 0.0, 9.81], dtype=F64).expand(len(t), 3).clone())
    # Three tracks whose pixels never move, observed every 0.1 s: a camera at rest.
    frames = torch.arange(0.1, 1.95, 0.1, dtype=F64)
    reference_pixels = torch.tensor([[100.0, 120.0], [400.0, 250.0], [600.0, 400.0]], dtype=F64)
    landmark = torch.arange(3).repeat(len(frames))
    references = torch.full((3,), 0.05, dtype=F64)
    tracks = FeatureTracks(frames.repeat_interleave(3), reference_pixels[landmark], landmark, references, reference_pixels)
    window = (0.0, 1.99)
    # The gyroscope's 0.1 rad/s is all bias: the rays agree exactly.
    assert _still_rms_rad(imu, tracks, rig, *window, torch.cat([turning[0], torch.zeros(3, dtype=F64)])) < 1e-9
    # Taken as a turn of 0.19 rad against pixels that stay put: 27 mrad RMS, beyond the 10 mrad gate.
    assert _still_rms_rad(imu, tracks, rig, *window, torch.zeros(6, dtype=F64)) > 0.02
    # No track with two rays in the window: nothing to agree.
    assert _still_rms_rad(imu, tracks, rig, 1.96, 1.99, torch.zeros(6, dtype=F64)) == math.inf


@pytest.mark.parametrize("case", ["definite", "indefinite", "hard"])
def test_the_magnitude_constrained_gravity_is_the_minimum_on_the_sphere(case):
    # min g^T S g - 2 g^T s on |g| = G against 200,000 points of the sphere (and their best's
    # neighbourhood), for a definite S, an indefinite one, and the hard case (s orthogonal to the
    # smallest eigenvector, where the secular root misses the sphere).
    gen = torch.Generator().manual_seed({"definite": 1, "indefinite": 2, "hard": 3}[case])
    basis = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))[0]
    spectra = {"definite": [0.5, 2.0, 7.0], "indefinite": [-3.0, 1.0, 4.0], "hard": [1.0, 2.0, 5.0]}
    eigenvalues = torch.tensor(spectra[case], dtype=torch.float64)
    matrix = basis @ torch.diag(eigenvalues) @ basis.T
    right = basis @ torch.tensor([0.0, 3.0, -2.0] if case == "hard" else [4.0, -1.0, 2.5], dtype=torch.float64)
    magnitude = 9.8
    gravity = _magnitude_constrained(matrix, right, magnitude)
    assert float(gravity.norm()) == pytest.approx(magnitude, rel=1e-12)

    def cost(g):
        return ((g @ matrix) * g).sum(-1) - 2 * (g @ right)

    points = torch.nn.functional.normalize(torch.randn(200_000, 3, generator=gen, dtype=torch.float64), dim=-1) * magnitude
    best = points[cost(points).argmin()]
    near = torch.nn.functional.normalize(best + 0.01 * torch.randn(200_000, 3, generator=gen, dtype=torch.float64), dim=-1) * magnitude
    lowest = float(torch.cat([cost(points), cost(near)]).min())
    found = float(cost(gravity))
    assert found <= lowest + 1e-9 * abs(lowest)
    assert found >= lowest - 1e-3 * abs(lowest)  # the sampled sphere comes close to it


def test_a_recording_too_short_for_a_window_says_how_long_it_must_be():
    # The message gave unrounded bounds (2.1000000000000005 s) and no hint of the length needed.
    scenario = tracks_scenario(duration_s=1.5, landmarks=60, seed=1)
    with pytest.raises(TorchsplineError, match=r"between 0\.300 s and 1\.445 s \(1\.145 s; .* at least 2\.35 s of IMU samples\)"):
        initialise_recording(scenario.imu_data, scenario.observations, scenario.rig, knot_spacing_s=0.1)
