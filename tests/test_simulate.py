"""``torchspline simulate``: the recordings agree with the truth they are written with, read from the files alone."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import yaml

from torchspline.cli import main
from torchspline.errors import TorchsplineError
from torchspline.io import read_corners_csv, read_imu_csv, read_poses, read_tracks
from torchspline.sim import DENSE_TRUTH_RATE_HZ, camera_imu_scenario, mocap_scenario, simulate_target_observations

F64 = torch.float64


def rotation_log(r: np.ndarray) -> np.ndarray:
    """The rotation vectors of rotation matrices ``(N, 3, 3)`` away from pi (arccos of the trace)."""
    angle = np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0))
    axis = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], -1)
    scale = np.where(angle > 1e-12, angle / (2 * np.sin(np.maximum(angle, 1e-12))), 0.5)
    return axis * scale[:, None]


def rotation_exp(v: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for rotation vectors ``(N, 3)``."""
    angle = np.linalg.norm(v, axis=-1)[:, None, None]
    k = np.zeros((len(v), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    k = k - k.transpose(0, 2, 1)
    safe = np.maximum(angle, 1e-300)
    return np.eye(3) + np.sin(angle) / safe * k + (1 - np.cos(angle)) / safe**2 * k @ k


def radtan_projection(p_cam: np.ndarray, intrinsics, coefficients) -> np.ndarray:
    """Pinhole with radial-tangential distortion (Kalibr's radtan: k1, k2, p1, p2), pixels ``(N, 2)``."""
    fu, fv, cu, cv = intrinsics
    k1, k2, p1, p2 = coefficients
    x, y = p_cam[:, 0] / p_cam[:, 2], p_cam[:, 1] / p_cam[:, 2]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([fu * xd + cu, fv * yd + cv], -1)


def dense_truth(folder):
    """The dense truth: seconds on its clock (from the first IMU stamp's origin) and ``T_world_x`` as numpy."""
    poses = read_poses(folder / "truth_dense_trajectory.txt")
    return poses.t_ns.numpy(), poses.T_world_body.numpy()


def body_rates(t_ns: np.ndarray, poses: np.ndarray):
    """Central differences of the dense truth at its inner samples: times (ns), angular velocity in the
    body frame (rad/s), acceleration in the world frame (m/s^2)."""
    h = 1.0 / DENSE_TRUTH_RATE_HZ
    r = poses[:, :3, :3]
    omega = rotation_log(np.einsum("nji,njk->nik", r[:-2], r[2:])) / (2 * h)  # R(t-h)^T R(t+h) ~ exp(2 h w)
    p = poses[:, :3, 3]
    acceleration = (p[2:] - 2 * p[1:-1] + p[:-2]) / h**2
    return t_ns[1:-1], omega, acceleration, r[1:-1]


def at(t_ns: np.ndarray, grid_ns: np.ndarray) -> np.ndarray:
    index = np.searchsorted(grid_ns, t_ns)
    assert np.array_equal(grid_ns[index], t_ns), "IMU stamps lie on the dense truth's grid"
    return index


@pytest.mark.parametrize("rolling", [False, True], ids=["global", "rolling"])
def test_noise_free_corners_and_imu_follow_the_dense_truth(tmp_path, rolling):
    args = ["simulate", "--noise-free", "--duration", "3", "--seed", "2", "--output", str(tmp_path)]
    assert main(args + (["--rolling-shutter"] if rolling else [])) == 0
    truth = yaml.safe_load((tmp_path / "truth.yaml").read_text())
    t_ns, T_world_imu = dense_truth(tmp_path)
    # The IMU: the dense truth's rates plus the written biases, gravity from truth.yaml.
    imu = read_imu_csv(tmp_path / "imu0.csv")
    grid, omega, acceleration, rotation = body_rates(t_ns, T_world_imu)
    rows = at(imu.t_ns.numpy()[2:-2], grid)
    gravity = np.array(truth["imu0"]["gravity_world"])
    gyroscope = omega[rows] + np.array(truth["imu0"]["gyroscope_bias"])
    specific = np.einsum("nji,nj->ni", rotation[rows], acceleration[rows] - gravity) + np.array(truth["imu0"]["accelerometer_bias"])
    assert np.abs(imu.gyroscope.numpy()[2:-2] - gyroscope).max() < 1e-5
    assert np.abs(imu.accelerometer.numpy()[2:-2] - specific).max() < 1e-3  # the second difference's own error (1.7e-4)
    # The corners: each projected with the camchain's intrinsics at its own row's exposure time,
    # t_cam + timeshift + line_delay * v on the IMU clock, poses interpolated linearly on the 1 ms grid.
    assert truth["cam0"]["distortion_model"] == "radtan"
    T_cam_imu = torch.tensor(truth["cam0"]["T_cam_imu"], dtype=F64)
    timeshift, line_delay = truth["cam0"]["timeshift_cam_imu"], truth["cam0"].get("line_delay", 0.0)
    assert (line_delay > 0) == rolling
    corners = read_corners_csv(tmp_path / "cam0_corners.csv")
    t_cam = np.repeat(corners.t_ns.numpy(), corners.mask.sum(-1).numpy())
    pixels = corners.pixels[corners.mask].numpy()
    points = corners.points_target[corners.mask].numpy()
    exposure_ns = t_cam + np.round((timeshift + line_delay * pixels[:, 1]) * 1e9).astype(np.int64)
    k = np.searchsorted(t_ns, exposure_ns) - 1
    w = (exposure_ns - t_ns[k]) / (t_ns[k + 1] - t_ns[k])
    position = (1 - w[:, None]) * T_world_imu[k, :3, 3] + w[:, None] * T_world_imu[k + 1, :3, 3]
    step = rotation_log(np.einsum("nji,njk->nik", T_world_imu[k, :3, :3], T_world_imu[k + 1, :3, :3]))
    R_world_imu = np.einsum("nij,njk->nik", T_world_imu[k, :3, :3], rotation_exp(step * w[:, None]))
    # Target frame = world frame (calibration recordings).
    p_imu = np.einsum("nji,nj->ni", R_world_imu, points - position)
    p_cam = p_imu @ T_cam_imu[:3, :3].numpy().T + T_cam_imu[:3, 3].numpy()
    projected = radtan_projection(p_cam, truth["cam0"]["intrinsics"], truth["cam0"]["distortion_coeffs"])
    assert np.abs(projected - pixels).max() < 1e-3  # 5e-7 global, 1.7e-4 rolling (the linear interpolation)


def test_noise_free_mocap_imu_follows_the_dense_body_truth(tmp_path):
    assert main(["simulate", "--mocap", "--noise-free", "--duration", "2", "--seed", "1", "--output", str(tmp_path)]) == 0
    truth = yaml.safe_load((tmp_path / "truth.yaml").read_text())["imu0"]
    t_ns, T_world_body = dense_truth(tmp_path)
    poses = read_poses(tmp_path / "poses.txt")  # noise-free: on the dense truth
    rows = at(poses.t_ns.numpy(), t_ns)
    assert np.abs(poses.T_world_body.numpy() - T_world_body[rows]).max() < 1e-8
    # The IMU on the body's clock moved by timeshift_poses_imu, its lever arm and rotation T_body_imu.
    imu = read_imu_csv(tmp_path / "imu0.csv")
    T_body_imu = np.array(truth["T_body_imu"])
    grid, omega, acceleration, rotation = body_rates(t_ns, T_world_body)
    shift_ns = round(truth["timeshift_poses_imu"] * 1e9)
    keep = slice(3, -3)
    body_ns = imu.t_ns.numpy()[keep] - shift_ns
    index = np.searchsorted(grid, body_ns)
    index = np.where(np.abs(grid[index - 1] - body_ns) < np.abs(grid[np.minimum(index, len(grid) - 1)] - body_ns), index - 1, index)
    assert np.abs(grid[index] - body_ns).max() <= 0.5e6
    R_body_imu = T_body_imu[:3, :3]
    gyroscope = omega[index] @ R_body_imu + np.array(truth["gyroscope_bias"])  # R_body_imu^T w_body
    error = np.abs(imu.gyroscope.numpy()[keep] - gyroscope).max()
    assert error < 1e-3, error  # 1.4e-4: the stamps rounded to the 1 ms grid


@pytest.mark.parametrize("duration_s, seed", [(2.9, 0), (10.099, 3), (0.7, 3)])
def test_mocap_scenarios_of_any_duration_and_offset(duration_s, seed):
    # A negative clock offset used to move the last IMU samples past the trajectory's end for 1 in 3
    # durations (a TimeRangeError, seed 0 at 2.9 s).
    scenario = mocap_scenario(duration_s=duration_s, seed=seed)
    assert scenario.imu_data.t_s.shape[0] >= math.floor(duration_s * 200) - 3


@pytest.mark.parametrize("duration", ["0.3", "0", "-1", "inf", "nan"])
@pytest.mark.parametrize("kind", [[], ["--mocap"], ["--tracks"]], ids=["camera", "mocap", "tracks"])
def test_simulate_refuses_durations_that_give_no_recording(tmp_path, capsys, kind, duration):
    assert main(["simulate", *kind, "--duration", duration, "--output", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "duration_s must be" in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    "args, pattern",
    [
        (["--mocap", "--rolling-shutter"], "a --mocap recording has none"),
        (["--landmarks", "20"], "need --tracks"),
        (["--mocap", "--outlier-fraction", "0.1"], "need --tracks"),
    ],
)
def test_simulate_refuses_options_it_would_ignore(tmp_path, capsys, args, pattern):
    assert main(["simulate", *args, "--duration", "1", "--output", str(tmp_path)]) == 2
    assert pattern in capsys.readouterr().err


def test_tracks_recording_names_its_wrong_matches(tmp_path):
    args = ["simulate", "--tracks", "--duration", "1", "--landmarks", "60", "--outlier-fraction", "0.1", "--seed", "4"]
    assert main([*args, "--output", str(tmp_path)]) == 0
    truth = yaml.safe_load((tmp_path / "truth.yaml").read_text())
    wrong = np.loadtxt(tmp_path / "truth_outliers.csv", delimiter=",", dtype=np.int64, ndmin=2)
    assert len(wrong) == truth["tracks"]["outliers"] > 0
    tracks = read_tracks(tmp_path / "tracks.csv")
    assert len(tracks.t_cam_s) + len(tracks.reference_t_cam_s) > len(wrong)
    t_ns, _ = dense_truth(tmp_path)
    assert np.all(np.diff(t_ns) == round(1e9 / DENSE_TRUTH_RATE_HZ))


@pytest.mark.parametrize(
    "make, kwargs, pattern",
    [
        (mocap_scenario, {"pose_rate_hz": 0.0}, "pose_rate_hz must be a positive number of hertz, got 0.0"),
        (mocap_scenario, {"pose_rate_hz": -100.0}, "pose_rate_hz must be a positive number of hertz"),
        (mocap_scenario, {"pose_rate_hz": math.nan}, "pose_rate_hz must be a positive number of hertz"),
        (mocap_scenario, {"position_noise_m": math.nan}, "position_noise_m must be a finite non-negative number of metres"),
        (mocap_scenario, {"rotation_noise_rad": -1e-3}, "rotation_noise_rad must be a finite non-negative number of radians"),
        (camera_imu_scenario, {"pixel_noise": math.nan}, "pixel_noise must be a finite non-negative number of pixels"),
        (camera_imu_scenario, {"pixel_noise": -1.0}, "pixel_noise must be a finite non-negative number of pixels, got -1.0"),
    ],
    ids=["rate-zero", "rate-negative", "rate-nan", "position-nan", "rotation-negative", "pixel-nan", "pixel-negative"],
)
def test_scenarios_refuse_bad_rates_and_noises(make, kwargs, pattern):
    # A zero pose rate was a ZeroDivisionError, a negative or NaN one a RuntimeError from torch.arange; a
    # NaN sigma gave NaN poses or pixels, and a negative one was taken as it came.
    with pytest.raises(TorchsplineError, match=pattern):
        make(duration_s=1.0, **kwargs)


def test_simulated_observations_refuse_bad_noise_and_iterations():
    scenario = camera_imu_scenario(duration_s=1.0, imu_noise=False, pixel_noise=0.0)
    frames = scenario.observations.t_cam_s[:2]
    with pytest.raises(TorchsplineError, match="pixel_noise must be a finite non-negative number of pixels, got inf"):
        simulate_target_observations(scenario.trajectory, scenario.rig, scenario.target, frames, pixel_noise=math.inf)
    with pytest.raises(TorchsplineError, match="iterations must be an int >= 1, got 0"):
        simulate_target_observations(scenario.trajectory, scenario.rig, scenario.target, frames, iterations=0)


def test_a_noise_free_twin_is_the_same_recording_less_its_noise():
    # The noise switches drew or skipped draws, so that every later draw moved: with the IMU's noise
    # off, the tracks had other lengths (653 against 639 for 5 s, seed 3) and the corners other noise.
    from torchspline.sim import camera_imu_scenario
    from torchspline.sim_tracks import tracks_scenario

    noisy, quiet = (tracks_scenario(duration_s=2.0, landmarks=80, seed=3, imu_noise=flag) for flag in (True, False))
    assert torch.equal(noisy.observations.pixels, quiet.observations.pixels)
    assert torch.equal(noisy.track_landmark, quiet.track_landmark)
    assert not torch.equal(noisy.imu_data.gyroscope, quiet.imu_data.gyroscope)
    noisy, quiet = (camera_imu_scenario(duration_s=1.0, seed=3, imu_noise=flag) for flag in (True, False))
    assert torch.equal(noisy.observations.pixels, quiet.observations.pixels)
    clean = camera_imu_scenario(duration_s=1.0, seed=3, pixel_noise=0.0)
    assert torch.equal(clean.imu_data.gyroscope, noisy.imu_data.gyroscope)
    assert 0.25 < float((noisy.observations.pixels - clean.observations.pixels).std()) < 0.35  # the 0.3 px noise alone
