"""Real data: EuRoC's imu_april camera-IMU calibration recording (../shared/data/euroc, skipped where absent)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
import torch

from torchspline import io
from torchspline.calibration import calibrate_camera_imu
from torchspline.lie import log_so3

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc"
APRIL = DATA / "imu_april"


@pytest.mark.slow
def test_imu_april_calibration_matches_the_published_one():
    if not APRIL.is_dir():
        pytest.skip(f"EuRoC sample data not found at {APRIL}")
    start = time.perf_counter()
    data = io.read_calibration_recording(APRIL / "imu0.csv.gz", APRIL / "cam0_corners.csv.gz", APRIL / "camchain.yaml", APRIL / "imu.yaml")
    result = calibrate_camera_imu(
        data.imu,
        data.observations,
        data.camera.camera,
        data.noise,
        knot_spacing_s=0.1,
    )
    elapsed = time.perf_counter() - start
    reference = io.read_transform(APRIL / "reference.yaml")
    error = torch.linalg.inv(reference) @ result.T_cam_imu
    rotation_deg = log_so3(error[:3, :3]).norm().item() * 180 / math.pi
    translation_mm = error[:3, 3].norm().item() * 1e3
    print(f"imu_april: {rotation_deg:.3f} deg, {translation_mm:.2f} mm, timeshift {result.timeshift_cam_imu * 1e3:.3f} ms, {elapsed:.0f} s")
    assert rotation_deg < 0.5
    assert translation_mm < 15.0
    assert abs(result.timeshift_cam_imu) < 2e-3
    assert result.reprojection_rms_px < 1.5


V1 = DATA / "V1_01_easy"


def _noise_floor(x: torch.Tensor) -> float:
    """White-noise level of a 200 Hz signal from its second differences: what no smooth trajectory explains."""
    d2 = x[2:] - 2 * x[1:-1] + x[:-2]
    return float(d2.square().mean().sqrt() / math.sqrt(6.0))


@pytest.mark.slow
def test_v1_01_easy_mocap_is_consistent_with_the_data():
    if not V1.is_dir():
        pytest.skip(f"EuRoC sample data not found at {V1}")
    from torchspline import MocapSequence, calibrate_imu_to_mocap
    from torchspline.records import ImuMeasurements

    start = time.perf_counter()
    sequence, _ = io.read_mocap_recording(V1 / "imu0.csv.gz", V1 / "groundtruth.txt.gz")
    # The first 60 s of ground truth (the whole 145 s flight takes 70-74 s, too long for CI; docs/benchmarks.md has it).
    t_end = float(sequence.t_poses_s[0]) + 60.0
    poses = sequence.t_poses_s < t_end
    samples = sequence.imu.t_s < t_end + 0.5
    imu = sequence.imu
    window = MocapSequence(
        ImuMeasurements(imu.t_s[samples], imu.gyroscope[samples], imu.accelerometer[samples]),
        sequence.t_poses_s[poses],
        sequence.T_world_body[poses],
    )
    noise = io.read_imu_yaml(APRIL / "imu.yaml")  # the same ADIS16448 as in imu_april
    (result,) = calibrate_imu_to_mocap([window], noise)
    elapsed = time.perf_counter() - start
    down = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    gravity_deg = math.degrees(math.acos(float(torch.nn.functional.cosine_similarity(result.gravity_world, down, dim=0))))
    rotation_deg = math.degrees(log_so3(result.T_body_imu[:3, :3]).norm().item())
    translation_mm = result.T_body_imu[:3, 3].norm().item() * 1e3
    floor_gyro, floor_accel = _noise_floor(imu.gyroscope[samples]), _noise_floor(imu.accelerometer[samples])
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
