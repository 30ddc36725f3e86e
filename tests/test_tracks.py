"""Feature-track recordings: the simulation (sim_tracks.py), its files, the track reader (io/tracks.py) and the CLI."""

from __future__ import annotations

import gzip
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from torchspline.cli import main
from torchspline.io import (
    InputFileError,
    read_camchain_entry,
    read_imu_csv,
    read_imu_yaml,
    read_poses,
    read_tracks,
    read_tracks_csv,
)
from torchspline.lie import inverse_se3, log_se3
from torchspline.records import FeatureTracks
from torchspline.residuals import InverseDepthReprojectionResidual
from torchspline.sim_tracks import TRACKS_SCENARIO_FILES, room_landmarks, tracks_scenario, write_tracks_scenario

START_NS = 1_600_000_000_000_000_000
HEADER = "#timestamp [ns],track_id,u,v\n"


@pytest.fixture(scope="module")
def rolling():
    return tracks_scenario(duration_s=2.0, landmarks=250, seed=4)


@pytest.fixture(scope="module")
def global_shutter():
    return tracks_scenario(duration_s=2.0, landmarks=250, seed=4, rolling_shutter=False)


def project(scenario, t_imu: torch.Tensor, points_world: torch.Tensor) -> torch.Tensor:
    """Pixels of world points ``(O, 3)`` at IMU times ``(O,)``, by the true trajectory and rig."""
    with torch.no_grad():
        cam_world = scenario.rig.T_cam_imu() @ inverse_se3(scenario.trajectory.evaluate(t_imu, derivatives=0).pose)
        points_cam = (cam_world[:, :3, :3] @ points_world.unsqueeze(-1)).squeeze(-1) + cam_world[:, :3, 3]
        pixels, valid = scenario.rig.camera.project(points_cam)
    assert bool(valid.all())
    return pixels


def observed_points(scenario) -> torch.Tensor:
    return scenario.landmarks_world[scenario.track_landmark[scenario.observations.landmark]]


@pytest.mark.parametrize("shutter", ["rolling", "global_shutter"])
def test_true_pixels_are_the_landmarks_at_their_row_times(shutter, request):
    scenario = request.getfixturevalue(shutter)
    obs, rig = scenario.observations, scenario.rig
    assert rig.line_delay.item() == (3e-5 if shutter == "rolling" else 0.0)
    t = rig.exposure_time(obs.t_cam_s, scenario.true_pixels[:, 1]).detach()
    assert (project(scenario, t, observed_points(scenario)) - scenario.true_pixels).abs().max() < 1e-6
    t_ref = rig.exposure_time(obs.reference_t_cam_s, scenario.true_reference_pixels[:, 1]).detach()
    reference = project(scenario, t_ref, scenario.landmarks_world[scenario.track_landmark])
    assert (reference - scenario.true_reference_pixels).abs().max() < 1e-6
    width, height = rig.camera.resolution
    for pixels in (scenario.true_pixels, scenario.true_reference_pixels):
        assert bool(((pixels >= 0) & (pixels <= torch.tensor([width, height], dtype=pixels.dtype))).all())
    depth = 1.0 / scenario.true_inverse_depth()
    assert bool(((depth > 1.0) & (depth <= 10.0)).all())
    # Noise at the requested level, on references and observations alike.
    noise = torch.cat([obs.pixels - scenario.true_pixels, obs.reference_pixels - scenario.true_reference_pixels])
    assert noise.std().item() == pytest.approx(0.5, rel=0.05)


def test_rolling_shutter_moves_each_pixel_by_its_row_delay(rolling, global_shutter):
    # Same seed: same motion and landmarks, whatever the shutter.
    assert torch.equal(rolling.landmarks_world, global_shutter.landmarks_world)
    poses = rolling.trajectory.evaluate(rolling.t_cam_s, derivatives=0).pose
    assert torch.equal(poses, global_shutter.trajectory.evaluate(rolling.t_cam_s, derivatives=0).pose)
    obs, rig = rolling.observations, rolling.rig
    points = observed_points(rolling)
    t_frame = (obs.t_cam_s + rig.timeshift).detach()
    global_pixels = project(rolling, t_frame, points)
    h = 1e-4
    pixel_rate = (project(rolling, t_frame + h, points) - project(rolling, t_frame - h, points)) / (2 * h)
    shift = rolling.true_pixels - global_pixels
    expected = pixel_rate * 3e-5 * rolling.true_pixels[:, 1:]  # to first order in the row's delay
    rms = shift.pow(2).mean().sqrt().item()
    assert rms > 1.0, "the motion should move pixels by more than a pixel over a frame's readout"
    assert (shift - expected).pow(2).mean().sqrt().item() < 0.05 * rms


def test_tracks_are_consecutive_bounded_and_sorted(rolling):
    obs = rolling.observations
    count = obs.reference_t_cam_s.shape[0]
    assert count > 100 and torch.equal(obs.reference_t_cam_s, rolling.t_cam_s[rolling.reference_frame])
    lengths = torch.bincount(obs.landmark, minlength=count) + 1  # the reference is not among the observations
    assert int(lengths.min()) >= 2 and int(lengths.max()) <= 30
    frame = rolling.observation_frame
    assert torch.equal(obs.t_cam_s, rolling.t_cam_s[frame])
    key = frame * count + obs.landmark
    assert bool((key[1:] > key[:-1]).all()), "observations by frame, then track"
    # Each track's frames follow its reference one by one; references are in order of first frame.
    for track in range(0, count, 7):
        frames = frame[obs.landmark == track]
        assert torch.equal(frames, rolling.reference_frame[track] + torch.arange(1, len(frames) + 1))
    assert bool((rolling.reference_frame[1:] >= rolling.reference_frame[:-1]).all())
    # No landmark is in two tracks at once.
    frames_of = torch.cat([rolling.reference_frame, frame])
    landmark_of = rolling.track_landmark[torch.cat([torch.arange(count), obs.landmark])]
    assert torch.unique(frames_of * 1000 + landmark_of).numel() == frames_of.numel()
    assert rolling.track_landmark.unique().numel() < count, "some landmark is tracked again after its track ends"


def test_inverse_depth_residual_at_the_truth_is_the_pixel_noise(rolling):
    obs = rolling.observations
    residual = InverseDepthReprojectionResidual(rolling.rig, rolling.true_inverse_depth(), sigma_px=0.5)
    clean = FeatureTracks(obs.t_cam_s, rolling.true_pixels, obs.landmark, obs.reference_t_cam_s, rolling.true_reference_pixels)
    exact_reference = FeatureTracks(obs.t_cam_s, obs.pixels, obs.landmark, obs.reference_t_cam_s, rolling.true_reference_pixels)
    with torch.no_grad():
        assert residual(rolling.trajectory, clean).abs().max() < 1e-6
        # Only the observation's own noise: RMS = pixel noise / sigma.
        assert residual(rolling.trajectory, exact_reference).pow(2).mean().sqrt().item() == pytest.approx(1.0, rel=0.05)
        # The reference's noise moves the ray too, about as much again: RMS near sqrt(2).
        noisy = residual(rolling.trajectory, obs).pow(2).mean().sqrt().item()
    assert 1.2 < noisy < 1.6


def test_outliers_replace_the_requested_fraction():
    scenario = tracks_scenario(duration_s=1.5, landmarks=200, outlier_fraction=0.1, seed=2)
    obs, outlier = scenario.observations, scenario.outlier
    assert int(outlier.sum()) == round(0.1 * len(outlier)) > 0
    error = (obs.pixels - scenario.true_pixels).norm(dim=-1)
    assert error[outlier].median() > 50.0 and error[~outlier].max() < 5.0
    residual = InverseDepthReprojectionResidual(scenario.rig, scenario.true_inverse_depth(), sigma_px=0.5)
    with torch.no_grad():
        whitened = residual(scenario.trajectory, obs).norm(dim=-1)
    assert whitened[outlier].median() > 20.0 and whitened[~outlier].median() < 3.0


def test_room_landmarks_lie_on_the_walls_and_floor():
    points = room_landmarks(400, generator=torch.Generator().manual_seed(1))
    on_wall = (points[:, 0].abs() == 5.0) | (points[:, 1].abs() == 4.0)
    on_floor = points[:, 2] == 0.0
    assert bool((on_wall | on_floor).all()) and on_wall.any() and on_floor.any()
    assert bool((points[:, 0].abs() <= 5.0).all() and (points[:, 1].abs() <= 4.0).all())


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"duration_s": 0.0}, "duration_s must be a positive number of seconds"),
        ({"outlier_fraction": 1.0}, r"outlier_fraction must be in \[0, 1\)"),
        ({"pixel_noise_px": -0.1}, "pixel_noise_px must be a finite non-negative number of pixels, got -0.1"),
        ({"pixel_noise_px": math.inf}, "pixel_noise_px must be a finite non-negative number of pixels, got inf"),
        ({"max_depth_m": math.nan}, "max_depth_m must be a positive number of metres, got nan"),
        ({"max_depth_m": -1.0}, "max_depth_m must be a positive number of metres"),
        ({"max_track_frames": 1}, "max_track_frames >= 2"),
    ],
)
def test_bad_scenario_arguments(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        tracks_scenario(**kwargs)


def test_written_files_read_back(rolling, tmp_path):
    paths = write_tracks_scenario(rolling, tmp_path, start_ns=START_NS)
    assert [p.name for p in paths] == list(TRACKS_SCENARIO_FILES) and all(p.is_file() for p in paths)
    assert [p.name for p in paths][:2] == ["imu0.csv", "tracks.csv"] and "truth_outliers.csv" in TRACKS_SCENARIO_FILES
    obs = rolling.observations
    rows = read_tracks_csv(tmp_path / "tracks.csv")
    count = obs.reference_t_cam_s.shape[0]
    assert torch.equal(rows.track_ids(), torch.arange(count)) and rows.single_observation_ids().numel() == 0
    assert (tmp_path / "tracks.csv").read_text().splitlines()[0] == HEADER.strip()
    read = rows.to_feature_tracks(START_NS)
    assert torch.equal(read.landmark, obs.landmark)
    assert (read.pixels - obs.pixels).abs().max() < 1e-6
    assert (read.reference_pixels - obs.reference_pixels).abs().max() < 1e-6
    # Times exact in nanoseconds.
    truth_ns = (obs.t_cam_s * 1e9).round().to(torch.int64)
    read_ns = (read.t_cam_s * 1e9).round().to(torch.int64)
    assert torch.equal(read_ns, truth_ns)
    reference_ns = (obs.reference_t_cam_s * 1e9).round().to(torch.int64)
    assert torch.equal((read.reference_t_cam_s * 1e9).round().to(torch.int64), reference_ns)
    assert int(rows.t_ns.min()) - START_NS == int(reference_ns.min()) == 50_000_000
    # The shorthand takes the file's first frame as time zero; gzip reads the same.
    gz = tmp_path / "tracks.csv.gz"
    gz.write_bytes(gzip.compress((tmp_path / "tracks.csv").read_bytes()))
    shorthand = read_tracks(gz)
    assert torch.allclose(shorthand.t_cam_s + rolling.t_cam_s[0], read.t_cam_s, atol=1e-12)
    assert torch.equal(shorthand.landmark, read.landmark)

    imu = read_imu_csv(paths[0])
    assert len(imu.t_ns) == len(rolling.imu_data.t_s) and int(imu.t_ns[0]) == START_NS
    entry = read_camchain_entry(paths[2])
    assert torch.allclose(entry.T_cam_imu, rolling.rig.T_cam_imu().detach(), atol=1e-12)
    assert entry.timeshift_cam_imu == pytest.approx(0.007) and entry.line_delay == pytest.approx(3e-5)
    assert read_imu_yaml(paths[3]).update_rate == 200.0
    poses = read_poses(paths[4])
    t_imu = rolling.t_cam_s + rolling.rig.timeshift.detach()
    assert torch.equal(poses.t_ns - START_NS, (t_imu * 1e9).round().to(torch.int64))
    truth_poses = rolling.trajectory.evaluate(t_imu, derivatives=0).pose.detach()
    assert log_se3(inverse_se3(truth_poses) @ poses.T_world_body).abs().max() < 1e-9
    truth = yaml.safe_load(paths[5].read_text())
    assert truth["imu0"]["gravity_world"] == pytest.approx([0.0, 0.0, -9.80665])
    assert truth["tracks"]["tracks"] == count and truth["tracks"]["pixel_noise_px"] == 0.5
    landmarks = np.loadtxt(paths[6], delimiter=",", comments="#")
    assert landmarks.shape == (count, 5) and np.array_equal(landmarks[:, 0], np.arange(count))
    assert np.array_equal(landmarks[:, 1], rolling.track_landmark.numpy())
    assert np.abs(landmarks[:, 2:] - rolling.landmarks_world[rolling.track_landmark].numpy()).max() < 1e-8


def test_cli_simulates_tracks(tmp_path, capsys):
    assert main(["simulate", "--tracks", "--rolling-shutter", "--duration", "4", "--seed", "3", "--output", str(tmp_path)]) == 0
    assert "tracks.csv" in capsys.readouterr().err
    tracks = read_tracks(tmp_path / "tracks.csv")
    assert tracks.reference_t_cam_s.shape[0] > 100 and float(tracks.t_cam_s.max()) < 4.0
    assert len(read_imu_csv(tmp_path / "imu0.csv").t_ns) == 4 * 200
    assert read_camchain_entry(tmp_path / "camchain.yaml").line_delay == pytest.approx(3e-5)
    assert len(read_poses(tmp_path / "truth_trajectory.txt").t_ns) == 79  # 20 Hz frames in (0, 4) s
    with pytest.raises(SystemExit) as caught:
        main(["simulate", "--tracks", "--mocap", "--output", str(tmp_path)])
    assert caught.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "tracks.csv"
    path.write_text(text)
    return path


def test_reader_accepts_any_row_order_and_drops_single_observations(tmp_path):
    rows = ["100,5,1.0,2.0", "100,2,3.0,4.0", "200,5,1.5,2.5", "300,5,1.75,2.75", "300,9,7.0,8.0", "200,2,3.5,4.5"]
    forward = read_tracks_csv(write(tmp_path, HEADER + "\n".join(rows) + "\n")).to_feature_tracks(0)
    backward_rows = read_tracks_csv(write(tmp_path, HEADER + "\n".join(reversed(rows)) + "\n"))
    backward = backward_rows.to_feature_tracks(0)
    assert torch.equal(backward_rows.track_ids(), torch.tensor([2, 5]))
    assert torch.equal(backward_rows.single_observation_ids(), torch.tensor([9]))
    for tracks in (forward, backward):
        assert torch.equal((tracks.reference_t_cam_s * 1e9).round().to(torch.int64), torch.tensor([100, 100]))
        assert torch.equal(tracks.reference_pixels, torch.tensor([[3.0, 4.0], [1.0, 2.0]], dtype=torch.float64))
        assert torch.equal(tracks.landmark, torch.tensor([0, 1, 1]))
        assert torch.equal(tracks.pixels, torch.tensor([[3.5, 4.5], [1.5, 2.5], [1.75, 2.75]], dtype=torch.float64))
        assert torch.equal((tracks.t_cam_s * 1e9).round().to(torch.int64), torch.tensor([200, 200, 300]))
    assert torch.equal(backward_rows.line[backward_rows.track_id == 9], torch.tensor([3]))


@pytest.mark.parametrize(
    "bad_row, line, patterns",
    [
        ("300,1,5.0", 4, ["expected 4 numeric columns", "got 3"]),
        ("300,1,5.0,6.0,7.0", 4, ["expected 4 numeric columns", "got 5"]),
        ("300,1.5,5.0,6.0", 4, [r"column 2 \(track_id\) must be an integer"]),
        ("300,-1,5.0,6.0", 4, [r"column 2 \(track_id\) must be non-negative, got -1"]),
        ("300,1,nan,6.0", 4, [r"column 3 \(u\) must be finite"]),
        ("300,1,5.0,abc", 4, [r"column 4 \(v\) must be a number"]),
        ("100,1,5.0,6.0", 4, ["track_id 1 is observed twice in the frame at 100 ns", "first on line 2"]),
    ],
)
def test_reader_rejects_bad_rows_with_their_line(tmp_path, bad_row, line, patterns):
    path = write(tmp_path, HEADER + "100,1,1.0,2.0\n200,1,1.5,2.5\n" + bad_row + "\n")
    with pytest.raises(InputFileError) as caught:
        read_tracks_csv(path)
    assert caught.value.line == line and str(caught.value).startswith(f"{path} line {line}: ")
    for pattern in patterns:
        assert re.search(pattern, str(caught.value)), str(caught.value)


def test_reader_rejects_missing_headers_and_files_without_tracks(tmp_path):
    with pytest.raises(InputFileError, match=r"line 1: .*header line must start with '#'"):
        read_tracks_csv(write(tmp_path, "timestamp [ns],track_id,u,v\n100,1,1.0,2.0\n"))
    with pytest.raises(InputFileError, match="has no data rows"):
        read_tracks_csv(write(tmp_path, HEADER))
    with pytest.raises(InputFileError, match="expected a track observed in at least 2 frames, got 2 observations"):
        read_tracks(write(tmp_path, HEADER + "100,1,1.0,2.0\n200,2,1.0,2.0\n"))
    with pytest.raises(InputFileError, match="no such file"):
        read_tracks_csv(tmp_path / "missing.csv")
    assert math.isfinite(read_tracks(write(tmp_path, HEADER + "100,1,1.0,2.0\n200,1,1.0,2.0\n"), t0_ns=0).t_cam_s.item())
