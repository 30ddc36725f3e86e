"""``torchspline demo``: simulate a rolling-shutter camera-IMU recording, calibrate it from the written
files, and compare the estimate with the truth."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

from . import io
from .calibration import calibrate_camera_imu
from .lie import log_so3
from .report import write_calibration_report
from .sim import camera_imu_scenario, write_scenario

__all__ = ["run_demo"]

DURATION_S = 12.0


def run_demo(folder: Path) -> int:
    """Simulate, write, read back, calibrate and report; returns the exit status."""
    start = time.perf_counter()
    scenario = camera_imu_scenario(duration_s=DURATION_S, rolling_shutter=True)
    write_scenario(scenario, folder / "recording")
    recording = folder / "recording"
    data = io.read_calibration_recording(
        recording / "imu0.csv", recording / "cam0_corners.csv", recording / "camchain.yaml", recording / "imu.yaml"
    )
    imu_data, observations, camera, noise = data.imu, data.observations, data.camera.camera, data.noise
    print(
        f"simulated {DURATION_S:.0f} s: {data.imu_samples} IMU samples, {data.corners} corners in "
        f"{len(observations.t_cam_s)} rolling-shutter frames; calibrating from the files in {recording}",
        flush=True,
    )

    def progress(iteration: int, cost: float) -> None:
        print(f"  iteration {iteration + 1}: cost {cost:.6g} ({time.perf_counter() - start:.0f} s)", flush=True)

    result = calibrate_camera_imu(
        imu_data, observations, camera, noise, rolling_shutter=True, knot_spacing_s=0.1, sigma_px=0.3, progress=progress
    )
    truth_T = scenario.rig.T_cam_imu().detach()
    error = torch.linalg.inv(truth_T) @ result.T_cam_imu
    rows = [
        ("rotation error (deg)", "0", f"{log_so3(error[:3, :3]).norm().item() * 180 / torch.pi:.3f}"),
        ("translation error (mm)", "0", f"{error[:3, 3].norm().item() * 1e3:.2f}"),
        ("timeshift_cam_imu (ms)", f"{scenario.rig.timeshift.item() * 1e3:.3f}", f"{result.timeshift_cam_imu * 1e3:.3f}"),
        ("line_delay (us/row)", f"{scenario.rig.line_delay.item() * 1e6:.3f}", f"{result.line_delay * 1e6:.3f}"),
    ]
    for name, true, est in (
        ("gyroscope_bias (rad/s)", scenario.imu.gyroscope_bias.value, result.gyroscope_bias),
        ("accelerometer_bias (m/s^2)", scenario.imu.accelerometer_bias.value, result.accelerometer_bias),
    ):
        rows.append((name, " ".join(f"{v:+.4f}" for v in true.tolist()), " ".join(f"{v:+.4f}" for v in est.tolist())))
    print(f"\n{'quantity':<28}{'truth':>26}  {'estimate':>26}")
    for name, true, est in rows:
        print(f"{name:<28}{true:>26}  {est:>26}")
    print(f"\nformal standard deviations: {result.standard_deviations_summary()}")
    print(f"\nT_cam_imu estimated:\n{result.T_cam_imu.numpy().round(5)}")
    print(
        f"residuals: reprojection {result.reprojection_rms_px:.3f} px RMS, gyroscope {result.gyroscope_rms:.4f} rad/s, "
        f"accelerometer {result.accelerometer_rms:.4f} m/s^2; solver: {result.solver.reason}"
    )
    plot = write_calibration_report(
        result, imu_data, observations, folder / "calibration.png", title="torchspline demo: simulated rolling-shutter recording"
    )
    if plot is not None:
        print(f"wrote {plot}")
    print(f"demo took {time.perf_counter() - start:.0f} s")
    sys.stdout.flush()
    return 0
