"""Real data: EuRoC's imu_april camera-IMU calibration recording (../shared/data/euroc, skipped where absent)."""

from __future__ import annotations

import dataclasses
import gzip
import importlib.util
import math
import time
from pathlib import Path

import pytest
import torch
import yaml

from torchspline import MocapSequence, calibrate_imu_to_mocap, io
from torchspline.calibration import calibrate_camera_imu
from torchspline.cli import main
from torchspline.lie import log_so3

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc"
APRIL = DATA / "imu_april"
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _pose_difference(expected: torch.Tensor, found: torch.Tensor) -> tuple[float, float]:
    """The rotation (degrees) and translation (mm) of ``inv(expected) @ found``, 4x4 transforms."""
    error = torch.linalg.inv(expected) @ found
    return math.degrees(log_so3(error[:3, :3]).norm().item()), error[:3, 3].norm().item() * 1e3


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    """The angle between two 3-vectors, degrees."""
    return math.degrees(math.acos(min(1.0, float(torch.nn.functional.cosine_similarity(a, b, dim=0)))))


@pytest.fixture(scope="module")
def april():
    """The imu_april recording as read, and the seconds the reading took."""
    if not APRIL.is_dir():
        pytest.skip(f"EuRoC sample data not found at {APRIL}")
    start = time.perf_counter()
    data = io.read_calibration_recording(APRIL / "imu0.csv.gz", APRIL / "cam0_corners.csv.gz", APRIL / "camchain.yaml", APRIL / "imu.yaml")
    return data, time.perf_counter() - start


@pytest.fixture(scope="module")
def april_calibration(april):
    """imu_april calibrated as recorded, and the seconds it took (reading included)."""
    data, reading_s = april
    start = time.perf_counter()
    result = calibrate_camera_imu(data.imu, data.observations, data.camera.camera, data.noise, knot_spacing_s=0.1)
    return result, reading_s + time.perf_counter() - start


@pytest.mark.slow
def test_imu_april_calibration_matches_the_published_one(april_calibration):
    result, elapsed = april_calibration
    rotation_deg, translation_mm = _pose_difference(io.read_transform(APRIL / "reference.yaml"), result.T_cam_imu)
    print(f"imu_april: {rotation_deg:.3f} deg, {translation_mm:.2f} mm, timeshift {result.timeshift_cam_imu * 1e3:.3f} ms, {elapsed:.0f} s")
    check = result.row_time_check
    print(f"imu_april, global shutter: a line delay would explain {check.explained_px:.4f} px, z = {check.z:.1f}")
    assert rotation_deg < 0.5
    assert translation_mm < 15.0
    assert result.warnings == []  # 72 s, converged, a global shutter: nothing to warn of
    assert abs(result.timeshift_cam_imu) < 2e-3
    assert result.reprojection_rms_px < 1.5


V1 = DATA / "V1_01_easy"
V1_NOISE = APRIL / "imu.yaml"  # the same ADIS16448 as in imu_april


def _noise_floor(x: torch.Tensor) -> float:
    """White-noise level of a 200 Hz signal from its second differences: what no smooth trajectory explains."""
    d2 = x[2:] - 2 * x[1:-1] + x[:-2]
    return float(d2.square().mean().sqrt() / math.sqrt(6.0))


@pytest.fixture(scope="module")
def v1_window() -> MocapSequence:
    """The first 60 s of V1_01_easy's ground truth with the IMU samples beside them (the whole 145 s
    flight takes 70-74 s, too long for CI; docs/benchmarks.md has it)."""
    if not V1.is_dir():
        pytest.skip(f"EuRoC sample data not found at {V1}")
    sequence, _ = io.read_mocap_recording(V1 / "imu0.csv.gz", V1 / "groundtruth.txt.gz")
    t_end = float(sequence.t_poses_s[0]) + 60.0
    poses = sequence.t_poses_s < t_end
    return MocapSequence(sequence.imu.select(sequence.imu.t_s < t_end + 0.5), sequence.t_poses_s[poses], sequence.T_world_body[poses])


@pytest.fixture(scope="module")
def v1_calibration(v1_window):
    """The window calibrated as recorded, and the seconds the calibration took."""
    start = time.perf_counter()
    (result,) = calibrate_imu_to_mocap([v1_window], io.read_imu_yaml(V1_NOISE))
    return result, time.perf_counter() - start


@pytest.mark.slow
def test_v1_01_easy_mocap_is_consistent_with_the_data(v1_window, v1_calibration):
    result, elapsed = v1_calibration
    imu = v1_window.imu
    down = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    gravity_deg = _angle_deg(result.gravity_world, down)
    rotation_deg = math.degrees(log_so3(result.T_body_imu[:3, :3]).norm().item())
    translation_mm = result.T_body_imu[:3, 3].norm().item() * 1e3
    floor_gyro, floor_accel = _noise_floor(imu.gyroscope), _noise_floor(imu.accelerometer)
    print(
        f"V1_01_easy 60 s: gravity {gravity_deg:.3f} deg from -z, T_body_imu {rotation_deg:.3f} deg {translation_mm:.1f} mm, "
        f"timeshift {result.timeshift_poses_imu * 1e3:.3f} ms, gyroscope RMS {result.gyroscope_rms:.4f} (floor {floor_gyro:.4f}) rad/s, "
        f"accelerometer RMS {result.accelerometer_rms:.3f} (floor {floor_accel:.3f}) m/s^2, "
        f"inflation {result.noise_inflation}, {elapsed:.0f} s"
    )
    assert gravity_deg < 0.5
    # The ground truth is the IMU's pose: identity up to the ~1 deg by which the dataset's body frame
    # and the gyroscope's axes differ (aligning angular velocities alone gives 1.05 deg about z).
    assert rotation_deg < 1.5 and translation_mm < 10.0
    assert abs(result.timeshift_poses_imu) < 2e-3  # the ground truth is stamped on the IMU clock
    # At or below the data's own sample-to-sample noise (vibration of the flying MAV): a wrong bias,
    # gravity or clock offset would show above it.
    assert result.gyroscope_rms < 1.1 * floor_gyro
    assert result.accelerometer_rms < 1.1 * floor_accel


# Clock conventions on real data, written down by Kalibr and fixed by the issues: t_imu = t_cam +
# timeshift_cam_imu and t_imu = t_poses + timeshift_poses_imu. Both EuRoC recordings have offsets of
# about zero, which cannot tell a sign; stamping the same data 10 ms later on the camera's (the
# mocap's) clock must lower the estimate by those 10 ms.
CLOCK_SHIFT_NS = 10_000_000


@pytest.mark.slow
def test_imu_april_timeshift_follows_the_camera_clock(april_calibration, tmp_path):
    unshifted, _ = april_calibration
    corners = tmp_path / "cam0_corners.csv"
    with gzip.open(APRIL / "cam0_corners.csv.gz", "rt") as source, corners.open("w") as target:
        for line in source:
            if not line.startswith("#"):
                stamp, rest = line.split(",", 1)
                line = f"{int(stamp) + CLOCK_SHIFT_NS},{rest}"
            target.write(line)
    output = tmp_path / "camchain-imucam.yaml"
    argv = ["calibrate", "--imu", str(APRIL / "imu0.csv.gz"), "--corners", str(corners), "--camera", str(APRIL / "camchain.yaml")]
    assert main([*argv, "--imu-config", str(APRIL / "imu.yaml"), "--output", str(output)]) == 0
    cam0 = yaml.safe_load(output.read_text())["cam0"]
    expected = unshifted.timeshift_cam_imu - CLOCK_SHIFT_NS * 1e-9
    print(f"imu_april, corners stamped 10 ms later: timeshift {cam0['timeshift_cam_imu'] * 1e3:.4f} ms, expected {expected * 1e3:.4f} ms")
    assert abs(cam0["timeshift_cam_imu"] - expected) < 1e-5
    T_cam_imu = torch.tensor(cam0["T_cam_imu"], dtype=torch.float64)
    assert torch.allclose(T_cam_imu, unshifted.T_cam_imu, atol=1e-5)


def _transform(axis: int, angle_deg: float, translation_m: tuple[float, float, float]) -> torch.Tensor:
    """A 4x4 rigid transform: a rotation about coordinate axis ``axis``, then ``translation_m``."""
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    i, j = [k for k in range(3) if k != axis]
    transform = torch.eye(4, dtype=torch.float64)
    transform[i, i], transform[i, j], transform[j, i], transform[j, j] = c, -s, s, c
    transform[:3, 3] = torch.tensor(translation_m, dtype=torch.float64)
    return transform


@pytest.mark.slow
def test_v1_01_easy_clock_and_frames_follow_the_mocap(v1_window, v1_calibration):
    """The mocap conventions on real data: ``T_body_imu`` is the IMU's pose in the body frame,
    ``gravity_world`` is in the mocap's world frame and t_imu = t_poses + ``timeshift_poses_imu``.
    V1_01_easy's body is the IMU, its world z-up and its clock the IMU's, which cannot tell
    ``T_body_imu`` from its inverse, a world-frame gravity from a fixed guess, nor the time shift's
    sign; the same flight in a y-up world (as OptiTrack's), with the body frame moved and the poses
    stamped 10 ms later, must move the answers by just those."""
    unshifted, _ = v1_calibration
    T_newbody_body = _transform(2, 30.0, (0.05, -0.10, 0.02))
    T_newworld_world = _transform(0, -90.0, (1.0, 2.0, 0.5))  # z-up -> y-up
    T_world_body = T_newworld_world @ v1_window.T_world_body @ torch.linalg.inv(T_newbody_body)
    moved = MocapSequence(v1_window.imu, v1_window.t_poses_s + CLOCK_SHIFT_NS * 1e-9, T_world_body)
    (result,) = calibrate_imu_to_mocap([moved], io.read_imu_yaml(V1_NOISE))
    rotation_deg, translation_mm = _pose_difference(T_newbody_body @ unshifted.T_body_imu, result.T_body_imu)
    gravity_deg = _angle_deg(result.gravity_world, T_newworld_world[:3, :3] @ unshifted.gravity_world)
    expected_s = unshifted.timeshift_poses_imu - CLOCK_SHIFT_NS * 1e-9
    print(
        f"V1_01_easy in a y-up world, body frame moved, poses 10 ms later: T_body_imu {rotation_deg:.4f} deg "
        f"{translation_mm:.2f} mm, gravity {gravity_deg:.4f} deg from the moved answers, timeshift "
        f"{result.timeshift_poses_imu * 1e3:.4f} ms, expected {expected_s * 1e3:.4f} ms"
    )
    # Not exact: the spline now follows the moved body's path, 0.11 m off the IMU's (measured with the
    # frames alone: 0.0007 deg, 0.88 mm, the time shift 0.008 ms from the unmoved one; with the clock
    # alone the time shift moved by 10.0000 ms and nothing else by 1e-5).
    assert rotation_deg < 0.05 and translation_mm < 2.0
    assert gravity_deg < 0.01
    assert abs(result.timeshift_poses_imu - expected_s) < 1e-4


@pytest.mark.slow
def test_imu_april_frames_follow_the_target_and_the_imu(april, april_calibration):
    """``gravity_world`` is in the target frame and ``T_cam_imu`` maps IMU-frame points to the camera
    frame, whatever the IMU's mounting: the same corners in a target frame turned by 120 degrees and
    moved, and the same readings in an IMU frame turned by 150 degrees about an oblique axis (the
    raw-data initialisation must find that rotation, nothing near the truth is given), must turn
    gravity with the target, move ``T_cam_imu`` by the IMU's rotation, turn the biases with it and
    leave the time shift alone."""
    unshifted, _ = april_calibration
    data, _ = april
    T_new_target = _transform(1, 120.0, (0.3, -0.2, 1.0))
    points = data.observations.points_target @ T_new_target[:3, :3].mT + T_new_target[:3, 3]
    moved = dataclasses.replace(data.observations, points_target=points)
    T_new_imu = _transform(0, 150.0, (0.0, 0.0, 0.0)) @ _transform(2, 40.0, (0.0, 0.0, 0.0))
    R_new_imu = T_new_imu[:3, :3]
    imu = data.imu
    turned = dataclasses.replace(imu, gyroscope=imu.gyroscope @ R_new_imu.mT, accelerometer=imu.accelerometer @ R_new_imu.mT)
    result = calibrate_camera_imu(turned, moved, data.camera.camera, data.noise, knot_spacing_s=0.1)
    rotation_deg, translation_mm = _pose_difference(unshifted.T_cam_imu @ torch.linalg.inv(T_new_imu), result.T_cam_imu)
    gravity_deg = _angle_deg(result.gravity_world, T_new_target[:3, :3] @ unshifted.gravity_world)
    print(
        f"imu_april, target frame moved and IMU frame turned: T_cam_imu {rotation_deg:.4f} deg {translation_mm:.3f} mm, "
        f"gravity {gravity_deg:.4f} deg from the moved answers"
    )
    assert rotation_deg < 0.01 and translation_mm < 0.1
    assert gravity_deg < 0.01
    assert abs(result.timeshift_cam_imu - unshifted.timeshift_cam_imu) < 1e-5
    assert torch.allclose(result.gyroscope_bias, R_new_imu @ unshifted.gyroscope_bias, atol=1e-6)
    assert torch.allclose(result.accelerometer_bias, R_new_imu @ unshifted.accelerometer_bias, atol=1e-5)


@pytest.mark.slow
def test_imu_april_rolling_shutter_model_finds_a_global_shutter(april, april_calibration):
    """EuRoC's cameras are global shutter: the rolling-shutter calibration on the same recording must
    find a line delay of about zero (a phone's is 10-30 us/row) and the same extrinsic."""
    global_shutter, _ = april_calibration
    data, _ = april
    result = calibrate_camera_imu(data.imu, data.observations, data.camera.camera, data.noise, knot_spacing_s=0.1, rolling_shutter=True)
    rotation_deg, translation_mm = _pose_difference(io.read_transform(APRIL / "reference.yaml"), result.T_cam_imu)
    rows = data.camera.camera.resolution[1]
    print(
        f"imu_april, rolling-shutter model: line delay {result.line_delay * 1e6:.3f} us/row "
        f"({result.line_delay * rows * 1e3:.3f} ms over {rows} rows), {rotation_deg:.3f} deg, {translation_mm:.2f} mm, "
        f"timeshift {result.timeshift_cam_imu * 1e3:.3f} ms"
    )
    assert abs(result.line_delay) < 2e-6
    assert rotation_deg < 0.5 and translation_mm < 15.0
    assert abs(result.timeshift_cam_imu - global_shutter.timeshift_cam_imu) < 1e-3


def _corners_as_tracks():
    """examples/euroc_corners_as_tracks.py, imported."""
    spec = importlib.util.spec_from_file_location("euroc_corners_as_tracks", EXAMPLES / "euroc_corners_as_tracks.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    return example


@pytest.mark.slow
def test_imu_april_target_free_fusion_follows_the_target(tmp_path):
    """Target-free fusion on real data: the AprilGrid's corners taken as feature tracks of unknown
    landmarks (no target geometry; examples/euroc_corners_as_tracks.py), the last 20 s of imu_april
    (which end with 7 s at rest, and whose tracks all start with the camera), against the camera poses
    from the target (PnP) and the published extrinsic."""
    from torchspline.fuse import fuse_tracks
    from torchspline.metrics import align_positions
    from torchspline.rig import CameraRig

    if not APRIL.is_dir():
        pytest.skip(f"EuRoC sample data not found at {APRIL}")
    paths = _corners_as_tracks().write_recording(tmp_path, APRIL, start_s=52.0)
    recording = io.read_fusion_recording(paths["imu"], paths["tracks"], paths["camchain"], APRIL / "imu.yaml")
    entry = recording.camera
    rig = CameraRig(entry.camera, entry.T_cam_imu, timeshift_cam_imu=entry.timeshift_cam_imu)
    fusion = fuse_tracks(recording.imu, recording.tracks, rig, recording.noise, rolling_shutter=False)

    truth = io.read_poses(paths["truth"])
    t_truth = (truth.t_ns - recording.start_ns).to(torch.float64) * 1e-9
    start, end = fusion.trajectory.time_range
    inside = (t_truth > start) & (t_truth < end)
    with torch.no_grad():
        estimate = fusion.trajectory.evaluate(t_truth[inside], derivatives=0).pose[:, :3, 3]
    alignment = align_positions(estimate, truth.T_world_body[inside][:, :3, 3])
    # The landmarks against the grid, rigidly: their metric scale comes from the accelerometer alone.
    tracks = fusion.tracks
    solved = tracks.landmark[fusion.inlier].unique()
    with torch.no_grad():
        exposed = rig.exposure_time(tracks.reference_t_cam_s[solved], tracks.reference_pixels[solved, 1])
        world_cam = fusion.trajectory.evaluate(exposed, derivatives=0).pose @ torch.linalg.inv(rig.T_cam_imu().detach())
        in_camera = rig.camera.unproject(tracks.reference_pixels[solved]) / fusion.inverse_depth[solved].unsqueeze(-1)
        landmarks = (world_cam[:, :3, :3] @ in_camera.unsqueeze(-1)).squeeze(-1) + world_cam[:, :3, 3]
    rows = [line.split(",") for line in paths["grid"].read_text().splitlines()[1:]]
    grid = {int(row[0]): [float(x) for x in row[1:]] for row in rows}
    corners = torch.tensor([grid[int(i)] for i in recording.track_ids[fusion.track_origin[solved]]], dtype=torch.float64)
    structure = align_positions(landmarks, corners)
    print(
        f"imu_april 52-72 s, target-free: ATE {alignment.rms_m * 1e3:.1f} mm over {int(inside.sum())} frames, "
        f"landmarks {structure.rms_m * 1e3:.1f} mm RMS from the grid ({len(corners)} corners), "
        f"reprojection RMS {fusion.reprojection_rms_px:.3f} px, {int(fusion.inlier.sum())} of {fusion.inlier.numel()} "
        f"observations kept, windows {fusion.initial.status}, {fusion.tracks_split} tracks split"
    )
    assert alignment.rms_m < 0.02
    assert structure.rms_m < 0.01
    assert fusion.reprojection_rms_px < 1.0


@pytest.mark.slow
def test_imu_april_target_free_fusion_refines_a_wrong_calibration(tmp_path):
    """Camera-IMU calibration without the target's geometry: 20 s of imu_april (20-40 s, moving) as
    feature tracks, started 2.1 deg, 21 mm and 4 ms from the published calibration, must land within
    the bounds the target-based calibration is held to (0.5 deg, 15 mm, 2 ms)."""
    from torchspline.calibration import standard_deviations_summary
    from torchspline.fuse import fuse_tracks
    from torchspline.lie import exp_so3
    from torchspline.rig import CameraRig

    if not APRIL.is_dir():
        pytest.skip(f"EuRoC sample data not found at {APRIL}")
    paths = _corners_as_tracks().write_recording(tmp_path, APRIL, start_s=20.0)
    recording = io.read_fusion_recording(paths["imu"], paths["tracks"], paths["camchain"], APRIL / "imu.yaml")
    imu, tracks = recording.imu.select(recording.imu.t_s < 20.0), recording.tracks.select(recording.tracks.t_cam_s < 19.9)
    published = recording.camera.T_cam_imu.to(torch.float64)
    offset = torch.eye(4, dtype=torch.float64)
    offset[:3, :3] = exp_so3(torch.tensor([0.02, -0.03, 0.01], dtype=torch.float64))
    offset[:3, 3] = torch.tensor([0.01, -0.015, 0.01], dtype=torch.float64)
    start = CameraRig(recording.camera.camera, offset @ published, timeshift_cam_imu=0.004)
    fusion = fuse_tracks(imu, tracks, start, recording.noise, rolling_shutter=False, refine_calibration=True)
    rotation_deg, translation_mm = _pose_difference(published, fusion.rig.T_cam_imu().detach())
    start_deg, start_mm = _pose_difference(published, offset @ published)
    timeshift_ms = float(fusion.rig.timeshift.detach()) * 1e3
    print(
        f"imu_april 20-40 s, target-free calibration from {start_deg:.2f} deg, {start_mm:.1f} mm, 4 ms off: "
        f"{rotation_deg:.3f} deg, {translation_mm:.1f} mm, timeshift {timeshift_ms:.3f} ms, reprojection RMS "
        f"{fusion.reprojection_rms_px:.3f} px; formal standard deviations {standard_deviations_summary(fusion.standard_deviations)}; "
        f"warnings {fusion.warnings}"
    )
    assert start_deg > 2.0 and start_mm > 20.0
    assert rotation_deg < 0.5 and translation_mm < 15.0
    assert abs(timeshift_ms) < 2.0
