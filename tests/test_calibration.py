"""Tests of the camera-IMU calibration's set-up (torchspline.calibration); its accuracy is tested on
EuRoC (tests/test_euroc.py) and on the demo's simulation (tests/test_cli.py)."""

from __future__ import annotations

import torch
from helpers import masked_garbage, torch_code_only

from torchspline import calibration
from torchspline.sim import camera_imu_scenario


def test_terms_in_chunks_give_the_same_calibration(monkeypatch):
    # The solver's sums do not depend on how the rows are cut into terms: frames in chunks of about
    # 500 corners and IMU samples in chunks of 150 against the default chunks (one term each here).
    s = camera_imu_scenario(duration_s=4.0, rolling_shutter=True)
    terms = []
    solve = calibration.levenberg_marquardt
    monkeypatch.setattr(
        calibration,
        "levenberg_marquardt",
        lambda objective, trajectory, t, **kw: terms.append(len(t)) or solve(objective, trajectory, t, **kw),
    )

    def calibrate():
        return calibration.calibrate_camera_imu(
            s.imu_data, s.observations, s.rig.camera, s.imu.noise, rolling_shutter=True, max_iterations=4
        )

    whole = calibrate()
    assert any("spans 4.0 s, under 10 s" in w for w in whole.warnings), whole.warnings  # 4 s of data
    monkeypatch.setattr(calibration, "_CHUNK_CORNERS", 500)
    monkeypatch.setattr(calibration, "_CHUNK_IMU_SAMPLES", 150)
    chunked = calibrate()
    assert terms[0] == 2 and terms[1] > 10, terms
    assert whole.solver.iterations == chunked.solver.iterations
    assert (chunked.T_cam_imu - whole.T_cam_imu).abs().max() < 1e-10
    assert abs(chunked.timeshift_cam_imu - whole.timeshift_cam_imu) < 1e-12
    assert abs(chunked.line_delay - whole.line_delay) < 1e-14
    assert torch.allclose(chunked.accelerometer_bias, whole.accelerometer_bias, atol=1e-10, rtol=0.0)


def test_the_torch_code_gives_the_c_loops_answers(monkeypatch):
    # Without the C loops (TORCHSPLINE_NATIVE=0) the calibration runs the torch code that a CUDA device
    # runs (the loops apply to CPU tensors only): a rolling shutter's, the same iterations and answers.
    s = camera_imu_scenario(duration_s=4.0, rolling_shutter=True)

    def calibrate():
        return calibration.calibrate_camera_imu(s.imu_data, s.observations, s.rig.camera, s.imu.noise, rolling_shutter=True)

    native = calibrate()
    torch_code_only(monkeypatch)
    eager = calibrate()
    assert native.solver.iterations == eager.solver.iterations
    assert (native.T_cam_imu - eager.T_cam_imu).abs().max() < 1e-10
    assert abs(native.timeshift_cam_imu - eager.timeshift_cam_imu) < 1e-12
    assert abs(native.line_delay - eager.line_delay) < 1e-14
    assert torch.allclose(native.accelerometer_bias, eager.accelerometer_bias, atol=1e-10, rtol=0.0)


def test_samples_masked_absent_are_left_out():
    # Nonsense in every 7th IMU sample, masked absent: the calibration of the samples without them.
    s = camera_imu_scenario(duration_s=4.0)
    masked, removed = masked_garbage(s.imu_data)

    def calibrate(imu):
        return calibration.calibrate_camera_imu(imu, s.observations, s.rig.camera, s.imu.noise, max_iterations=3)

    got, expected = calibrate(masked), calibrate(removed)
    assert got.imu_samples_used == expected.imu_samples_used < 0.9 * s.imu_data.t_s.shape[-1]
    # Equal inputs, equal answers up to rounding (kernels may round differently by the data's alignment).
    assert torch.allclose(got.T_cam_imu, expected.T_cam_imu, rtol=0.0, atol=1e-12)
    assert abs(got.timeshift_cam_imu - expected.timeshift_cam_imu) < 1e-13
    assert abs(got.gyroscope_rms - expected.gyroscope_rms) < 1e-12 and got.gyroscope_rms < 0.1


def test_knots_too_coarse_for_the_recording_are_refused():
    # 8 s at 1.9 s knots: the margins (twice the spacing at either end) and a knot interval need 9.5 s
    # (at 2 s, the fit reported a NaN reprojection RMS of no corners; at 5 s the C loop refused).
    import pytest

    from torchspline.errors import InitialisationError

    s = camera_imu_scenario(duration_s=8.0)
    with pytest.raises(InitialisationError, match=r"more than 9.500 s at knot_spacing_s = 1.9 s.*a smaller knot spacing"):
        calibration.calibrate_camera_imu(s.imu_data, s.observations, s.rig.camera, s.imu.noise, knot_spacing_s=1.9)


def test_a_rolling_shutter_calibrated_as_a_global_one_is_warned_of():
    # The demo's 30 us/row rolling shutter fitted without a line delay leaves residuals that follow the
    # image row (0.63 px RMS against 0.42 px with the line delay); its global-shutter twin does not.
    found = {}
    for rolling in (True, False):
        s = camera_imu_scenario(duration_s=12.0, rolling_shutter=rolling, seed=0)
        found[rolling] = calibration.calibrate_camera_imu(s.imu_data, s.observations, s.rig.camera, s.imu.noise, sigma_px=0.3)
    rolling, global_ = found[True].row_time_check, found[False].row_time_check
    assert rolling.explained_px > 0.1 and abs(rolling.z) > 30 and rolling.suggests_rolling_shutter()
    assert global_.explained_px < 0.005 and abs(global_.z) < 3 and not global_.suggests_rolling_shutter()
    assert any("rolling shutter" in w for w in found[True].warnings)
    assert found[False].warnings == []
    s = camera_imu_scenario(duration_s=12.0, rolling_shutter=True, seed=0)
    fitted = calibration.calibrate_camera_imu(s.imu_data, s.observations, s.rig.camera, s.imu.noise, sigma_px=0.3, rolling_shutter=True)
    assert fitted.row_time_check is None and fitted.warnings == []


def test_the_formal_standard_deviations_match_the_errors_over_simulated_recordings():
    # Over 8 simulated recordings (the noise the sigmas say), the errors of T_cam_imu's rotation and
    # translation and of the time shift divided by their formal standard deviations have an RMS of 1:
    # measured 1.00 over the 56 values (seeds 0-7). A covariance off by a factor of 2 (sigmas off by
    # 1.41) would give 0.71 or 1.41; one that forgot to marginalise the trajectory, far below 1.
    from torchspline.lie import log_so3

    ratios = []
    for seed in range(8):
        s = camera_imu_scenario(duration_s=12.0, rolling_shutter=False, seed=seed)
        result = calibration.calibrate_camera_imu(s.imu_data, s.observations, s.rig.camera, s.imu.noise, sigma_px=0.3)
        sigma = result.standard_deviations
        truth = s.rig.T_cam_imu().detach()
        rotation = log_so3(truth[:3, :3] @ result.T_cam_imu[:3, :3].mT)  # about the camera's axes
        translation = result.T_cam_imu[:3, 3] - truth[:3, 3]
        timeshift = torch.tensor([result.timeshift_cam_imu - s.rig.timeshift.item()], dtype=torch.float64)
        ratios += [rotation / sigma["T_cam_imu_rotation_rad"], translation / sigma["T_cam_imu_translation_m"]]
        ratios.append(timeshift / sigma["timeshift_cam_imu_s"])
        assert set(sigma) == {
            "T_cam_imu_rotation_rad",
            "T_cam_imu_translation_m",
            "timeshift_cam_imu_s",
            "gyroscope_bias_rad_s",
            "accelerometer_bias_m_s2",
        }
        assert sigma["gyroscope_bias_rad_s"].shape == (3,) and sigma["timeshift_cam_imu_s"].shape == ()
    rms = float(torch.cat(ratios).square().mean().sqrt())
    print(f"errors over formal standard deviations, RMS of {len(ratios) // 3 * 7} values: {rms:.3f}")
    assert 0.8 < rms < 1.25, rms


def test_a_non_finite_corner_marked_present_is_refused_with_its_frame():
    # The PnP poses skipped it as missing, the joint solve's cost was NaN ("the initial cost is not
    # finite" after 0 iterations), and the row-time check then raised a TimeRangeError at t = nan.
    import math

    import pytest

    from torchspline.errors import InitialisationError
    from torchspline.records import TargetObservations

    s = camera_imu_scenario(duration_s=4.0, rolling_shutter=False)
    pixels = s.observations.pixels.clone()
    pixels[50, 3] = math.nan
    broken = TargetObservations(s.observations.t_cam_s, pixels, s.observations.points_target, s.observations.mask)
    with pytest.raises(InitialisationError, match="frame 50, corner 3"):
        calibration.calibrate_camera_imu(s.imu_data, broken, s.rig.camera, s.imu.noise)
    mask = torch.ones(pixels.shape[:-1], dtype=torch.bool) if s.observations.mask is None else s.observations.mask.clone()
    mask[50, 3] = False  # marked absent: calibrated
    absent = TargetObservations(s.observations.t_cam_s, pixels, s.observations.points_target, mask)
    assert calibration.calibrate_camera_imu(s.imu_data, absent, s.rig.camera, s.imu.noise).solver.iterations > 0


def test_the_reports_per_frame_rms_leaves_frames_without_corners_out():
    from torchspline.report import per_frame_rms

    residual = torch.tensor([[[3.0, 4.0], [0.0, 0.0]], [[1.0, 1.0], [float("nan"), 0.0]], [[5.0, 5.0], [5.0, 5.0]]], dtype=torch.float64)
    mask = torch.tensor([[True, True], [True, False], [False, False]])
    rms = per_frame_rms(residual, mask)
    assert torch.allclose(rms[:2], torch.tensor([12.5**0.5, 2**0.5], dtype=torch.float64))
    assert torch.isnan(rms[2])  # no corners: not a 0 px frame


def test_a_gap_of_the_frames_is_calibrated_through_on_the_imu_alone():
    # No frames from 6 to 12 s of a 20 s recording. The trajectory had started as the camera spline moved
    # to IMU time over its whole span, the gap included, where that spline extrapolates (5 rad/s off);
    # the solve ended 60 deg, 2.5 m and 249 ms off (reprojection 83 px). Now the knots there start on
    # the geodesic between the gap's ends and the IMU alone shapes them: 0.036 deg, 0.45 mm, 6.90 ms.
    from torchspline.lie import log_so3

    s = camera_imu_scenario(duration_s=20.0, seed=0, rolling_shutter=False)
    seen = (s.observations.t_cam_s < 6.0) | (s.observations.t_cam_s > 12.0)
    got = calibration.calibrate_camera_imu(s.imu_data, s.observations.select(seen), s.rig.camera, s.imu.noise)
    truth = s.rig.T_cam_imu().detach()
    assert float(log_so3(got.T_cam_imu[:3, :3].mT @ truth[:3, :3]).norm()) < 1e-3  # rad
    assert float((got.T_cam_imu[:3, 3] - truth[:3, 3]).norm()) < 5e-3  # m
    assert abs(got.timeshift_cam_imu - 0.007) < 1e-3
    assert got.reprojection_rms_px < 0.5
