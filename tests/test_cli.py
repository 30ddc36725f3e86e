"""The command line: simulate, calibrate end to end, and every bad-input case of calibrate."""

from __future__ import annotations

import gzip
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from torchspline.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("recording")
    assert main(["simulate", "--output", str(folder), "--duration", "6"]) == 0
    return folder


def calibrate_args(folder: Path, output: Path, **override: Path) -> list[str]:
    files = {
        "imu": folder / "imu0.csv",
        "corners": folder / "cam0_corners.csv",
        "camera": folder / "camchain.yaml",
        "imu_config": folder / "imu.yaml",
    }
    files.update(override)
    return [
        "calibrate",
        "--imu",
        str(files["imu"]),
        "--corners",
        str(files["corners"]),
        "--camera",
        str(files["camera"]),
        "--imu-config",
        str(files["imu_config"]),
        "--output",
        str(output),
    ]


def test_simulate_writes_the_formats(recording):
    imu_lines = (recording / "imu0.csv").read_text().splitlines()
    assert imu_lines[0] == "#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z" and len(imu_lines) == 1 + 6 * 200
    corner_lines = (recording / "cam0_corners.csv").read_text().splitlines()
    assert corner_lines[0] == "#timestamp [ns],tag_id,corner_idx,u,v,target_x,target_y,target_z"
    truth = yaml.safe_load((recording / "truth.yaml").read_text())
    assert set(truth) == {"cam0", "imu0"} and len(truth["cam0"]["T_cam_imu"]) == 4


def run_cli(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "torchspline", *args], capture_output=True, text=True, timeout=600)


def bad_file(tmp_path: Path, name: str, content: bytes | str) -> Path:
    path = tmp_path / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


BAD_IMU = {
    "out of order": ("imu0.csv", "1000,0,0,0,0,0,9.8\n900,0,0,0,0,0,9.8\n", "line 2"),
    "NaN": ("imu0.csv", "1000,0,0,nan,0,0,9.8\n", "line 1"),
    "short row": ("imu0.csv", "1000,0,0,0,0,9.8\n", "line 1"),
    "non-numeric": ("imu0.csv", "1000,0,0,zero,0,0,9.8\n", "line 1"),
    "empty": ("imu0.csv", "", "imu0.csv"),
    "binary": ("imu0.csv", b"\x00\x01\x02\xff\xfe", "imu0.csv"),
}


@pytest.mark.parametrize("case", sorted(BAD_IMU))
def test_bad_imu_files(recording, tmp_path, case):
    name, content, where = BAD_IMU[case]
    output = tmp_path / "out.yaml"
    result = run_cli(calibrate_args(recording, output, imu=bad_file(tmp_path, name, content)))
    assert result.returncode == 2
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert "imu0.csv" in result.stderr and where in result.stderr
    assert not output.exists()


def test_missing_file_and_existing_output_kept(recording, tmp_path):
    output = tmp_path / "out.yaml"
    output.write_text("keep me\n")
    result = run_cli(calibrate_args(recording, output, corners=tmp_path / "nowhere.csv"))
    assert result.returncode == 2 and "nowhere.csv" in result.stderr and "Traceback" not in result.stderr
    assert output.read_text() == "keep me\n"


@pytest.mark.parametrize(
    "name, content, expected",
    [
        ("camchain.yaml", "cam0: [unclosed\n", "camchain.yaml"),
        (
            "camchain.yaml",
            "cam0:\n  camera_model: omni\n  intrinsics: [1, 1, 1, 1]\n  distortion_model: none\n  resolution: [10, 10]\n",
            "omni",
        ),
        (
            "imu.yaml",
            "accelerometer_noise_density: -1\naccelerometer_random_walk: 1\ngyroscope_noise_density: 1\n"
            "gyroscope_random_walk: 1\nupdate_rate: 200\n",
            "accelerometer_noise_density",
        ),
    ],
)
def test_bad_yaml_files(recording, tmp_path, name, content, expected):
    key = "camera" if name.startswith("camchain") else "imu_config"
    result = run_cli(calibrate_args(recording, tmp_path / "out.yaml", **{key: bad_file(tmp_path, name, content)}))
    assert result.returncode == 2 and expected in result.stderr and name in result.stderr
    assert "Traceback" not in result.stderr


def test_no_time_overlap(recording, tmp_path):
    lines = (recording / "imu0.csv").read_text().splitlines()
    shifted = [lines[0]] + [f"{int(line.split(',', 1)[0]) + 10**12},{line.split(',', 1)[1]}" for line in lines[1:]]
    imu = bad_file(tmp_path, "imu0.csv", "\n".join(shifted) + "\n")
    result = run_cli(calibrate_args(recording, tmp_path / "out.yaml", imu=imu))
    assert result.returncode == 2 and "overlap" in result.stderr and "Traceback" not in result.stderr


def test_imu_samples_overlapping_the_frames_by_too_few_name_the_imu_file(recording, tmp_path):
    # Two IMU samples inside the frames' span: a shape check deep inside the fit had said so, naming no file.
    lines = (recording / "imu0.csv").read_text().splitlines()
    imu = bad_file(tmp_path, "imu0.csv", "\n".join([lines[0], *lines[len(lines) // 2 : len(lines) // 2 + 2]]) + "\n")
    result = run_cli(calibrate_args(recording, tmp_path / "out.yaml", imu=imu))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert f"{imu}: expected at least 3 IMU samples within the time span of the frames of cam0_corners.csv, got 2" in result.stderr


def test_too_little_data_for_the_knots(recording, tmp_path):
    # Knots too coarse for the recording, or corners in five frames: one line that says what was
    # expected (they were RuntimeErrors from torch.arange and the C loop, with a traceback).
    lines = (recording / "cam0_corners.csv").read_text().splitlines()
    times = list(dict.fromkeys(line.split(",", 1)[0] for line in lines[1:]))[:5]
    kept = [line for line in lines[1:] if line.split(",", 1)[0] in times]
    five_frames = bad_file(tmp_path, "cam0_corners.csv", "\n".join([lines[0], *kept]) + "\n")
    cases = [
        (calibrate_args(recording, tmp_path / "out.yaml") + ["--knot-spacing", "2"], "knot_spacing_s = 2.0 s"),
        (calibrate_args(recording, tmp_path / "out.yaml", corners=five_frames), "expected a trajectory over more than two knot intervals"),
    ]
    for args, expected in cases:
        result = run_cli(args)
        assert result.returncode == 2 and expected in result.stderr and "Traceback" not in result.stderr, result.stderr
        assert not (tmp_path / "out.yaml").exists()


@pytest.mark.slow
def test_calibrate_end_to_end_gzip(recording, tmp_path):
    for name in ("imu0.csv", "cam0_corners.csv"):
        with open(recording / name, "rb") as src, gzip.open(tmp_path / (name + ".gz"), "wb") as dst:
            shutil.copyfileobj(src, dst)
    output = tmp_path / "out.yaml"
    camchain = yaml.safe_load((recording / "camchain.yaml").read_text())
    camchain["cam0"] |= {"rostopic": "/cam0/image_raw", "cam_overlaps": []}  # Kalibr's keys we do not model
    (tmp_path / "camchain.yaml").write_text(yaml.safe_dump(camchain))
    args = calibrate_args(
        recording, output, imu=tmp_path / "imu0.csv.gz", corners=tmp_path / "cam0_corners.csv.gz", camera=tmp_path / "camchain.yaml"
    )
    assert main(args) == 0
    result = yaml.safe_load(output.read_text())
    truth = yaml.safe_load((recording / "truth.yaml").read_text())
    assert set(result) >= {"cam0", "imu0", "residuals"}
    assert "line_delay" not in result["cam0"]
    assert result["cam0"]["rostopic"] == "/cam0/image_raw" and result["cam0"]["cam_overlaps"] == []  # kept, as Kalibr needs them
    import torch

    from torchspline.lie import log_so3

    error = torch.linalg.inv(torch.tensor(truth["cam0"]["T_cam_imu"])) @ torch.tensor(result["cam0"]["T_cam_imu"])
    # Figures measured on this 6 s recording; see the issue notes for what limits the translation.
    assert log_so3(error[:3, :3]).norm() * 180 / torch.pi < 0.5
    assert abs(result["cam0"]["timeshift_cam_imu"] - truth["cam0"]["timeshift_cam_imu"]) < 1e-3
    assert result["residuals"]["reprojection_rms_px"] < 1.0
    sigma = result["solver"]["standard_deviations"]  # the formal ones, SI units; no line delay without --rolling-shutter
    assert set(sigma) == {
        "T_cam_imu_rotation_rad",
        "T_cam_imu_translation_m",
        "timeshift_cam_imu_s",
        "gyroscope_bias_rad_s",
        "accelerometer_bias_m_s2",
    }
    assert (
        all(0 < v < 0.01 for v in sigma["T_cam_imu_rotation_rad"] + sigma["T_cam_imu_translation_m"])
        and 0 < sigma["timeshift_cam_imu_s"] < 1e-3
    )
    assert (tmp_path / "out-report.png").stat().st_size > 10_000  # the default report beside the output


@pytest.mark.slow
def test_demo_recovers_the_simulated_calibration(tmp_path, capsys):
    assert main(["demo", "--output", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    values = {
        line[:28].strip(): line[28:].split()
        for line in out.splitlines()
        if line[:28].strip() in ("rotation error (deg)", "translation error (mm)", "timeshift_cam_imu (ms)", "line_delay (us/row)")
    }
    assert float(values["rotation error (deg)"][-1]) < 0.2
    assert float(values["translation error (mm)"][-1]) < 5.0
    truth_ms, estimate_ms = map(float, values["timeshift_cam_imu (ms)"])
    assert abs(truth_ms - estimate_ms) < 0.5
    truth_ld, estimate_ld = map(float, values["line_delay (us/row)"])
    assert abs(truth_ld - estimate_ld) < 0.5
    assert (tmp_path / "calibration.png").stat().st_size > 10_000


# --- Outputs checked before the work ----------------------------------------------------------------


def test_outputs_that_would_replace_an_input_or_cannot_be_written_fail_first(recording, tmp_path, capsys):
    imu_before = (recording / "imu0.csv").read_bytes()
    cases = [
        (calibrate_args(recording, recording / "imu0.csv"), "is also an input"),
        (calibrate_args(recording, tmp_path / "missing" / "out.yaml"), "does not exist"),
        (calibrate_args(recording, tmp_path), "is a folder"),
        (calibrate_args(recording, tmp_path / "out.yaml") + ["--report", str(tmp_path / "out.yaml")], "names the same file"),
        (calibrate_args(recording, tmp_path / "out.yaml") + ["--report", str(tmp_path / "report.tmp")], "expected an image suffix"),
        (calibrate_args(recording, tmp_path / "out.yaml") + ["--report", str(tmp_path / "none" / "r.png")], "does not exist"),
    ]
    for args, expected in cases:
        start = time.perf_counter()
        assert main(args) == 2
        err = capsys.readouterr().err
        assert expected in err and "read " not in err, err  # refused before the recording was read
        assert time.perf_counter() - start < 2.0
    assert (recording / "imu0.csv").read_bytes() == imu_before
    assert not (tmp_path / "out.yaml").exists()


@pytest.mark.parametrize("value", ["nan", "inf", "0", "-1", "soon"])
@pytest.mark.parametrize("option", ["--knot-spacing", "--max-offset"])
def test_option_values_that_are_not_positive_numbers_are_refused(recording, tmp_path, capsys, option, value):
    # NaN passed the old "<= 0" test: a traceback from torch.arange (calibrate), or a message naming no option.
    with pytest.raises(SystemExit) as caught:
        main(calibrate_args(recording, tmp_path / "out.yaml") + [option, value])
    assert caught.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}: expected a positive finite number, got '{value}'" in err
    assert len(err.splitlines()) == 1, err  # one line, as for every bad input (argparse added its usage block)


def test_outputs_are_checked_as_the_writers_see_them(recording, tmp_path, capsys):
    # A symbolic link is replaced, not followed: one to a missing folder is a valid output (it was
    # refused as "the folder . does not exist"); a device is refused, not replaced by a regular file.
    from torchspline.cli import _check_outputs

    inputs = [recording / "imu0.csv"]
    dangling = tmp_path / "dangling.yaml"
    dangling.symlink_to(tmp_path / "missing" / "x.yaml")
    _check_outputs(inputs, [dangling])
    for device in ("/dev/stdout", "/dev/null"):
        with pytest.raises(ValueError, match="is a device or another special file"):
            _check_outputs(inputs, [device])
    link_to_input = tmp_path / "link.csv"
    link_to_input.symlink_to(recording / "imu0.csv")
    with pytest.raises(ValueError, match="is also an input"):
        _check_outputs(inputs, [link_to_input])


def test_knots_finer_than_a_millisecond_are_refused(recording, tmp_path, capsys):
    with pytest.raises(SystemExit) as caught:
        main(calibrate_args(recording, tmp_path / "out.yaml") + ["--knot-spacing", "1e-9"])  # asked for terabytes
    assert caught.value.code == 2 and "expected a knot spacing of at least 0.001 s, got '1e-9'" in capsys.readouterr().err


def test_figures_take_the_format_of_their_suffix_png_without_one(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchspline._figures import save_figure
    from torchspline.io import OutputFileError

    path = save_figure(plt.figure(), tmp_path / "report")  # the temporary name's ".tmp" set the format: an error
    assert path.read_bytes().startswith(b"\x89PNG")
    assert save_figure(plt.figure(), tmp_path / "report.pdf").read_bytes().startswith(b"%PDF")
    with pytest.raises(OutputFileError, match=r"report\.tmp: expected an image suffix"):
        save_figure(plt.figure(), tmp_path / "report.tmp")
    (tmp_path / "folder.png").mkdir()
    with pytest.raises(OutputFileError, match=r"folder\.png: cannot write it"):
        save_figure(plt.figure(), tmp_path / "folder.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.png", "report", "report.pdf"]  # no temporary file left


def test_simulate_refuses_a_folder_with_another_kind_of_recording(tmp_path, capsys):
    assert main(["simulate", "--duration", "1", "--output", str(tmp_path)]) == 0
    assert main(["simulate", "--duration", "1", "--seed", "1", "--output", str(tmp_path)]) == 0  # the same kind: replaced
    assert main(["simulate", "--mocap", "--duration", "1", "--output", str(tmp_path)]) == 2
    assert "holds cam0_corners.csv, camchain.yaml of another kind" in capsys.readouterr().err
    assert not (tmp_path / "poses.txt").exists()


@pytest.mark.parametrize("seed", ["99999999999999999999", "-1", "one"])
def test_simulate_refuses_seeds_torch_cannot_take(tmp_path, capsys, seed):
    # 1e20 had ended in "Overflow when unpacking long long" from inside torch's generator.
    with pytest.raises(SystemExit) as caught:
        main(["simulate", "--duration", "1", "--seed", seed, "--output", str(tmp_path)])
    assert caught.value.code == 2
    assert f"argument --seed: expected an integer seed in [0, 2^63), got '{seed}'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_simulate_refuses_durations_it_cannot_hold(tmp_path, capsys):
    # 1e9 s had ended in an out-of-memory traceback (0, inf and NaN: tests/test_simulate.py).
    assert main(["simulate", "--duration", "1e9", "--output", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--duration: expected a duration of at most 3600 s (an hour), got 1e+09" in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())


def test_standard_deviations_that_could_not_be_computed_are_written_as_null(recording, tmp_path, capsys):
    # Knots finer than the IMU's samples (5 ms at 200 Hz): the Gauss-Newton matrix at the solution does
    # not factorise and the formal standard deviations are NaN. The command had ended in an error after
    # the whole solve ("... is nan; only finite numbers are written") and written nothing.
    output = tmp_path / "out.yaml"
    assert main(calibrate_args(recording, output) + ["--knot-spacing", "0.005"]) == 0
    err = capsys.readouterr().err
    assert "warning: the formal standard deviations of T_cam_imu_rotation_rad" in err and "written as null" in err, err
    document = yaml.safe_load(output.read_text())
    sigmas = document["solver"]["standard_deviations"]
    assert sigmas["timeshift_cam_imu_s"] is None and sigmas["T_cam_imu_rotation_rad"] == [None, None, None]
    assert abs(document["cam0"]["timeshift_cam_imu"]) > 0  # the calibration itself is written


def test_non_finite_warnings_name_the_standard_deviations_that_are_not_finite():
    import torch

    from torchspline.calibration import non_finite_warnings

    finite = {"a": torch.tensor([1.0, 2.0]), "b": torch.tensor(3.0)}
    assert non_finite_warnings(finite) == [] and non_finite_warnings(None) == []
    (line,) = non_finite_warnings({**finite, "c": torch.tensor([1.0, float("nan")]), "d": torch.tensor(float("inf"))})
    assert "of c, d are not finite" in line


def test_the_calibration_yaml_is_a_kalibr_camchain_entry_of_the_result(tmp_path):
    # The calibration's T_cam_imu maps IMU-frame points into the camera frame, as Kalibr's camchain
    # T_cam_imu does (not T_imu_cam), and t_imu = t_cam + timeshift_cam_imu: written and read back by
    # the camchain reader, the entry holds the result's values, not their inverses.
    import torch

    from torchspline.cli import _calibration_yaml
    from torchspline.io import read_camchain_entry, write_yaml_atomic
    from torchspline.lie import exp_se3

    T_cam_imu = exp_se3(torch.tensor([0.05, -0.02, 0.1, 0.3, -1.2, 1.5], dtype=torch.float64))
    zero = torch.zeros(3, dtype=torch.float64)
    result = SimpleNamespace(
        T_cam_imu=T_cam_imu, timeshift_cam_imu=0.0042, line_delay=2.5e-5, gyroscope_bias=zero, accelerometer_bias=zero,
        gravity_world=torch.tensor([0.0, 0.0, -9.81], dtype=torch.float64), reprojection_rms_px=0.3, gyroscope_rms=0.01,
        accelerometer_rms=0.1, corners_used=100, imu_samples_used=1000, standard_deviations={},
        solver=SimpleNamespace(iterations=3, converged=True, reason="converged"),
    )  # fmt: skip
    camera = {
        "camera_model": "pinhole", "intrinsics": [458.654, 457.296, 367.215, 248.375], "distortion_model": "radtan",
        "distortion_coeffs": [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05], "resolution": [752, 480],
    }  # fmt: skip
    path = tmp_path / "camchain.yaml"
    write_yaml_atomic(path, _calibration_yaml(result, camera, rolling_shutter=True))
    entry = read_camchain_entry(path)
    assert torch.allclose(entry.T_cam_imu, T_cam_imu, rtol=0, atol=1e-12)
    assert entry.timeshift_cam_imu == 0.0042 and entry.line_delay == 2.5e-5
