"""Tests of torchspline.io: every bad input names its file and line, gzip equals plain, EuRoC and TUM
poses agree, quaternion orders, atomic writes, and the real EuRoC files (skipped where absent)."""

from __future__ import annotations

import datetime
import gzip
import math
import os
import pickle
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from helpers import pose_error

from torchspline import (
    CameraModel,
    CameraModelError,
    CameraRig,
    ImuConfigError,
    ImuMeasurements,
    ImuNoise,
    TargetObservations,
    _pytorch_kinematics,
)
from torchspline.errors import ShapeError
from torchspline.io import (
    CamchainEntry,
    CameraFileError,
    ImuConfigFileError,
    InputFileError,
    OutputFileError,
    read_camchain,
    read_camchain_entry,
    read_corners_csv,
    read_imu_csv,
    read_imu_yaml,
    read_poses,
    read_transform,
    read_yaml,
    relative_seconds,
    write_tum,
    write_yaml_atomic,
)
from torchspline.lie import exp_se3

F64 = torch.float64
EUROC = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "euroc"

IMU_HEADER = "#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n"
EUROC_IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"
)
IMU_ROWS = (
    "1403715273262142976,-0.0020943951023931952,0.017453292519943295,0.07749261878854824,9.0874956666666655,0.130755,-3.693838\n"
    "1403715273267142912,-0.0013962634015954637,0.019547687622336492,0.07819075048934597,9.0793234583333327,0.122583,-3.693838\n"
    "1403715273272143104,-0.001,0.02,0.078,9.08,0.12,-3.69\n"
)
CORNER_HEADER = "#timestamp [ns],tag_id,corner_idx,u,v,target_x,target_y,target_z\n"
# Three frames with 2, 3 and 1 corners.
CORNER_ROWS = (
    "1000,0,0,10.5,20.5,0.0,0.0,0.0\n"
    "1000,0,1,11.5,21.5,0.088,0.0,0.0\n"
    "2000,0,0,12.5,22.5,0.0,0.0,0.0\n"
    "2000,1,3,13.5,23.5,0.1144,0.088,0.0\n"
    "2000,5,2,14.5,24.5,0.5,0.6,0.0\n"
    "3000,2,2,15.5,25.5,0.3,0.4,0.0\n"
)
CAMCHAIN = """\
cam0:
  camera_model: pinhole
  intrinsics: [458.654, 457.296, 367.215, 248.375]
  distortion_model: radtan
  distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
  resolution: [752, 480]
"""
IMU_YAML = """\
# ADIS16448
accelerometer_noise_density: 2.0e-3
accelerometer_random_walk: 3e-3
gyroscope_noise_density: 1.6968e-04
gyroscope_random_walk: 1.9393e-05
update_rate: 200.0
rostopic: /imu0
"""
SIN45 = math.sqrt(0.5)
# A pose rotated 90 degrees about z, at (1, 2, 3): EuRoC (w, x, y, z) and TUM (x, y, z, w).
EUROC_POSE_ROW = f"1403715274302140000,1.0,2.0,3.0,{SIN45!r},0.0,0.0,{SIN45!r}\n"
TUM_POSE_ROW = f"1403715274.30214 1.0 2.0 3.0 0.0 0.0 {SIN45!r} {SIN45!r}\n"
R_Z90 = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=F64)


def write(folder: Path, name: str, text: str | bytes, *, compress: bool = False) -> Path:
    data = text.encode() if isinstance(text, str) else text
    path = folder / name
    path.write_bytes(gzip.compress(data) if compress else data)
    return path


def raises_at(error: type[Exception], path: Path, line: int | None, *patterns: str):
    """A context manager asserting ``error`` whose message starts with ``path`` (and ``line N``) and
    contains every pattern (regular expressions)."""
    where = re.escape(str(path)) + (rf" line {line}:" if line is not None else ":")
    return pytest.raises(error, match="^" + where + "".join(f"(?=.*{p})" for p in patterns))


def camchain_with(**changes: object) -> str:
    entry = yaml.safe_load(CAMCHAIN)["cam0"]
    entry.update(changes)
    return yaml.safe_dump({"cam0": entry}, sort_keys=False, default_flow_style=None)


def euroc_poses_text(t_ns: torch.Tensor, T_world_body: torch.Tensor) -> str:
    """EuRoC ground truth, 17 columns (the last 9 filler), written independently of the reader: the
    quaternion by Shepperd's method from the rotation, which the poses here keep away from 180 degrees."""
    lines = [
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
        "v_x, v_y, v_z, b_w_x, b_w_y, b_w_z, b_a_x, b_a_y, b_a_z"
    ]
    for t, T in zip(t_ns.tolist(), T_world_body.tolist()):
        w = 0.5 * math.sqrt(1.0 + T[0][0] + T[1][1] + T[2][2])
        x, y, z = ((T[2][1] - T[1][2]) / (4 * w), (T[0][2] - T[2][0]) / (4 * w), (T[1][0] - T[0][1]) / (4 * w))
        values = [T[0][3], T[1][3], T[2][3], w, x, y, z] + [0.5] * 9
        lines.append(",".join([str(t), *(repr(v) for v in values)]))
    return "\n".join(lines) + "\n"


def some_poses(count: int = 20) -> torch.Tensor:
    """Poses with rotations up to ~100 degrees about varying axes."""
    angle = torch.linspace(-1.7, 1.7, count, dtype=F64)
    axis = torch.nn.functional.normalize(torch.stack([torch.cos(angle), torch.sin(2 * angle), torch.ones_like(angle)], -1), dim=-1)
    k = torch.zeros(count, 3, 3, dtype=F64)
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k = k - k.transpose(-1, -2)
    s, c = torch.sin(angle)[:, None, None], torch.cos(angle)[:, None, None]
    T = torch.eye(4, dtype=F64).repeat(count, 1, 1)
    T[:, :3, :3] = torch.eye(3, dtype=F64) + s * k + (1 - c) * k @ k
    T[:, :3, 3] = torch.stack([angle, 2 * angle, angle**2], -1)
    return T


# --- Errors every reader shares -----------------------------------------------------------------------

READERS = {
    "imu_csv": (read_imu_csv, "imu0.csv", IMU_HEADER + IMU_ROWS),
    "corners_csv": (read_corners_csv, "cam0_corners.csv", CORNER_HEADER + CORNER_ROWS),
    "poses": (read_poses, "groundtruth.txt", "# t tx ty tz qx qy qz qw\n" + TUM_POSE_ROW),
    "camchain": (read_camchain, "camchain.yaml", CAMCHAIN),
    "imu_yaml": (read_imu_yaml, "imu.yaml", IMU_YAML),
}


@pytest.fixture(params=list(READERS))
def reader(request: pytest.FixtureRequest):
    return READERS[request.param]


def test_input_file_error_message_and_pickle():
    error = InputFileError("imu0.csv", "expected 7 numeric columns, got 6", line=17)
    assert str(error) == "imu0.csv line 17: expected 7 numeric columns, got 6"
    assert isinstance(error, ValueError)
    copy = pickle.loads(pickle.dumps(error))
    assert (str(copy), copy.path, copy.line) == (str(error), "imu0.csv", 17)
    assert str(InputFileError("camchain.yaml", "no such file")) == "camchain.yaml: no such file"


def test_missing_file(reader, tmp_path):
    read, name, _ = reader
    path = tmp_path / name
    with raises_at(InputFileError, path, None, "no such file"):
        read(path)


def test_directory_instead_of_file(reader, tmp_path):
    read, name, _ = reader
    path = tmp_path / name
    path.mkdir()
    with raises_at(InputFileError, path, None, "directory"):
        read(path)


def test_empty_file(reader, tmp_path):
    read, name, _ = reader
    path = write(tmp_path, name, "")
    with raises_at(InputFileError, path, None, "is empty"):
        read(path)
    path = write(tmp_path, name + ".gz", "", compress=True)
    with raises_at(InputFileError, path, None, "empty"):
        read(path)


def test_only_comments(reader, tmp_path):
    read, name, _ = reader
    path = write(tmp_path, name, "# a header\n\n   \n# nothing else\n")
    with raises_at(InputFileError, path, None, "no (data rows|YAML document)"):
        read(path)


def test_binary_file(reader, tmp_path):
    read, name, text = reader
    lines = text.splitlines(keepends=True)
    path = write(tmp_path, name, "".join(lines[:2]).encode() + b"\x00\x01\x02binary\n")
    with raises_at(InputFileError, path, 3, "binary", "NUL"):
        read(path)
    path = write(tmp_path, name, lines[0].encode() + b"caf\xe9\n")  # Latin-1, not UTF-8
    with raises_at(InputFileError, path, 2, "not UTF-8", "0xe9"):
        read(path)


def test_corrupt_gzip(reader, tmp_path):
    read, name, text = reader
    path = write(tmp_path, name + ".gz", gzip.compress(text.encode())[:-12])
    with raises_at(InputFileError, path, None, "gzip"):
        read(path)


def test_gzip_detected_by_magic_not_name(reader, tmp_path):
    read, name, text = reader
    plain = read(write(tmp_path, name, text))
    compressed_without_suffix = read(write(tmp_path, "compressed_" + name, text, compress=True))
    plain_with_suffix = read(write(tmp_path, "plain_" + name + ".gz", text))
    compressed = read(write(tmp_path, name + ".gz", text, compress=True))
    for other in (compressed_without_suffix, plain_with_suffix, compressed):
        assert_same(plain, other)


def assert_same(a: object, b: object) -> None:
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    elif isinstance(a, tuple):
        assert type(a) is type(b) and len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    elif isinstance(a, CameraModel):
        assert a.to_kalibr() == b.to_kalibr()
    elif hasattr(a, "__dataclass_fields__"):
        for field in a.__dataclass_fields__:
            assert_same(getattr(a, field), getattr(b, field))
    else:
        assert a == b


# --- IMU CSV ------------------------------------------------------------------------------------------


def test_imu_csv_values_and_dtypes(tmp_path):
    samples = read_imu_csv(write(tmp_path, "imu0.csv", EUROC_IMU_HEADER + IMU_ROWS))
    assert samples.t_ns.dtype == torch.int64 and samples.t_ns.shape == (3,)
    assert samples.t_ns[0].item() == 1403715273262142976  # exact: no float64 in between
    assert samples.gyroscope.dtype == F64 and samples.gyroscope.shape == (3, 3)
    assert samples.accelerometer.shape == (3, 3)
    assert samples.gyroscope[0].tolist() == [-0.0020943951023931952, 0.017453292519943295, 0.07749261878854824]
    assert samples.accelerometer[2].tolist() == [9.08, 0.12, -3.69]


@pytest.mark.parametrize(
    "header",
    [IMU_HEADER, EUROC_IMU_HEADER, "", "# any comment at all\n", "\ufeff" + IMU_HEADER],
    ids=["short", "euroc", "none", "comment", "bom"],
)
def test_imu_csv_headers_and_line_ends(tmp_path, header):
    reference = read_imu_csv(write(tmp_path, "reference.csv", IMU_HEADER + IMU_ROWS))
    assert_same(reference, read_imu_csv(write(tmp_path, "imu0.csv", header + IMU_ROWS)))
    crlf = (header + IMU_ROWS).replace("\n", "\r\n")
    assert_same(reference, read_imu_csv(write(tmp_path, "crlf.csv", crlf)))
    cr = (header + IMU_ROWS).replace("\n", "\r")  # classic Mac OS
    assert_same(reference, read_imu_csv(write(tmp_path, "cr.csv", cr)))
    trailing = (header + IMU_ROWS).replace("\n", ",\n")  # a spreadsheet's trailing delimiter
    assert_same(reference, read_imu_csv(write(tmp_path, "trailing.csv", trailing)))


def test_utf16_text_is_named_as_such(reader, tmp_path):
    read, name, text = reader
    path = write(tmp_path, name, text.encode("utf-16"))  # as Windows PowerShell's ">" writes it
    with raises_at(InputFileError, path, None, "UTF-16", "save it as UTF-8"):
        read(path)


def test_imu_csv_short_row_message(tmp_path):
    rows = IMU_ROWS.splitlines(keepends=True)
    path = write(tmp_path, "imu0.csv", IMU_HEADER + "\n" + rows[0] + rows[1].rsplit(",", 1)[0] + "\n" + rows[2])
    with pytest.raises(InputFileError) as caught:
        read_imu_csv(path)
    assert str(caught.value) == (f"{path} line 4: expected 7 numeric columns (timestamp, w_x, w_y, w_z, a_x, a_y, a_z), got 6")
    assert caught.value.line == 4 and caught.value.path == str(path)


@pytest.mark.parametrize(
    "row, line, patterns",
    [
        ("1403715273277143040,0,0,0,0,0,0,0", 5, ["expected 7 numeric columns", "got 8"]),
        ("1403715273277143040,0,0,abc,0,0,0", 5, [r"column 4 \(w_z\)", "'abc'"]),
        ("1403715273277143040,0,0,,0,0,0", 5, [r"column 4 \(w_z\)", "must be a number"]),
        ("1403715273277143040.5,0,0,0,0,0,0", 5, [r"column 1 \(timestamp\)", "integer"]),
        ("1.4037152732771430e18,0,0,0,0,0,0", 5, [r"column 1 \(timestamp\)", "integer"]),
        ("99999999999999999999,0,0,0,0,0,0", 5, [r"column 1 \(timestamp\)", "int64"]),
        ("1403715273277143040,0,0,nan,0,0,0", 5, [r"column 4 \(w_z\)", "finite", "nan"]),
        ("1403715273277143040,0,0,0,0,inf,0", 5, [r"column 6 \(a_y\)", "finite", "inf"]),
        ("1403715273277143040,0,0,0,0,0,-inf", 5, [r"column 7 \(a_z\)", "finite"]),
        ("1403715273272143104,0,0,0,0,0,0", 5, ["strictly increasing", "1403715273272143104 ns after 1403715273272143104 ns on line 4"]),
        ("1403715273262142976,0,0,0,0,0,0", 5, ["strictly increasing"]),
    ],
    ids=["long", "word", "blank", "fraction", "float", "overflow", "nan", "inf", "-inf", "repeat", "backwards"],
)
def test_imu_csv_bad_rows(tmp_path, row, line, patterns):
    path = write(
        tmp_path,
        "imu0.csv",
        IMU_HEADER + IMU_ROWS + row + "\n" + IMU_ROWS.splitlines()[0].replace("1403715273262142976", "1403715299999999999") + "\n",
    )
    with raises_at(InputFileError, path, line, *patterns):
        read_imu_csv(path)


def test_imu_csv_header_without_hash(tmp_path):
    path = write(tmp_path, "imu0.csv", IMU_HEADER.lstrip("#") + IMU_ROWS)
    with raises_at(InputFileError, path, 1, r"column 1 \(timestamp\)", "header line must start with '#'"):
        read_imu_csv(path)


def test_imu_csv_error_line_counts_comments_and_blanks(tmp_path):
    rows = IMU_ROWS.splitlines()
    path = write(tmp_path, "imu0.csv", "\n".join([IMU_HEADER.strip(), "", rows[0], "# note", "", rows[1], "1,2,3"]) + "\n")
    with raises_at(InputFileError, path, 7, "got 3"):
        read_imu_csv(path)


def test_imu_measurements_relative_times(tmp_path):
    samples = read_imu_csv(write(tmp_path, "imu0.csv", IMU_ROWS))
    start_ns = 1403715273262142000
    measurements = samples.to_measurements(start_ns)
    assert isinstance(measurements, ImuMeasurements)
    assert measurements.t_s.dtype == F64
    assert torch.equal(measurements.t_s, (samples.t_ns - start_ns).to(F64) * 1e-9)
    assert measurements.t_s[0].item() == 976 * 1e-9  # the difference is exact in int64
    # Converting the absolute nanoseconds first loses them: float64 spacing at 1.4e18 is 256 ns.
    assert (samples.t_ns.to(F64) - start_ns)[0].item() != 976
    assert torch.equal(measurements.gyroscope, samples.gyroscope)
    assert torch.equal(relative_seconds(samples.t_ns, torch.tensor(start_ns)), measurements.t_s)


@pytest.mark.parametrize("start", [1.5, "0", True, torch.tensor([1, 2]), torch.tensor(1.0)])
def test_relative_seconds_rejects_non_integer_start(start):
    with pytest.raises(ShapeError, match="start_ns"):
        relative_seconds(torch.tensor([1, 2]), start)


def test_relative_seconds_keep_nanoseconds_over_an_hour():
    # An hour and 7 ns after the start is 3600.000000007 s, which float64 holds to 5e-13 s: the int64
    # difference must reach it whole (float32 of 3.6e12 ns would be off by up to 131 us).
    start_ns = 1403715273262142000
    t_ns = torch.tensor([start_ns + 7, start_ns + 3_600_000_000_007], dtype=torch.int64)
    seconds = relative_seconds(t_ns, start_ns)
    assert seconds.dtype == F64
    assert abs(seconds[0].item() - 7e-9) < 1e-21 and abs(seconds[1].item() - 3600.000000007) < 1e-12


def test_relative_seconds_rejects_float_times():
    with pytest.raises(ShapeError, match="int64"):
        relative_seconds(torch.tensor([1.0, 2.0], dtype=F64), 0)


# --- Corner CSV ---------------------------------------------------------------------------------------


def test_corners_grouped_and_padded(tmp_path):
    frames = read_corners_csv(write(tmp_path, "cam0_corners.csv", CORNER_HEADER + CORNER_ROWS))
    assert frames.t_ns.tolist() == [1000, 2000, 3000] and frames.t_ns.dtype == torch.int64
    assert frames.mask.tolist() == [[True, True, False], [True, True, True], [True, False, False]]
    assert frames.pixels.shape == (3, 3, 2) and frames.pixels.dtype == F64
    assert frames.points_target.shape == (3, 3, 3) and frames.points_target.dtype == F64
    assert frames.tag_id.tolist() == [[0, 0, -1], [0, 1, 5], [2, -1, -1]]
    assert frames.corner_idx.tolist() == [[0, 1, -1], [0, 3, 2], [2, -1, -1]]
    assert frames.pixels[1, 2].tolist() == [14.5, 24.5]
    assert frames.points_target[1, 1].tolist() == [0.1144, 0.088, 0.0]
    assert torch.equal(frames.pixels[~frames.mask], torch.zeros(3, 2, dtype=F64))
    assert torch.equal(frames.points_target[~frames.mask], torch.zeros(3, 3, dtype=F64))


def test_corners_to_observations(tmp_path):
    frames = read_corners_csv(write(tmp_path, "cam0_corners.csv", CORNER_ROWS))
    observations = frames.to_observations(start_ns=500)
    assert isinstance(observations, TargetObservations)
    assert torch.equal(observations.t_cam_s, torch.tensor([500, 1500, 2500], dtype=F64) * 1e-9)
    assert torch.equal(observations.mask, frames.mask)
    assert torch.equal(observations.pixels, frames.pixels)


@pytest.mark.parametrize(
    "row, patterns",
    [
        ("3000,2,3,15.5,25.5,0.3", ["expected 8 numeric columns", "got 6"]),
        ("3000,x,3,15.5,25.5,0.3,0.4,0.0", [r"column 2 \(tag_id\)", "integer"]),
        ("3000,2,3.5,15.5,25.5,0.3,0.4,0.0", [r"column 3 \(corner_idx\)", "integer"]),
        ("3000,2,3,15.5,nan,0.3,0.4,0.0", [r"column 5 \(v\)", "finite"]),
        ("3000,2,3,15.5,25.5,0.3,0.4,inf", [r"column 8 \(target_z\)", "finite"]),
        ("3000,-1,3,15.5,25.5,0.3,0.4,0.0", [r"column 2 \(tag_id\)", "non-negative"]),
        ("2999,2,3,15.5,25.5,0.3,0.4,0.0", ["non-decreasing", "2999 ns after 3000 ns on line 7"]),
        ("3000,2,2,15.6,25.6,0.3,0.4,0.0", ["tag_id 2, corner_idx 2 appears twice", "first on line 7"]),
    ],
    ids=["short", "tag", "corner", "nan", "inf", "negative", "backwards", "duplicate"],
)
def test_corners_bad_rows(tmp_path, row, patterns):
    path = write(tmp_path, "cam0_corners.csv", CORNER_HEADER + CORNER_ROWS + row + "\n")
    with raises_at(InputFileError, path, 8, *patterns):
        read_corners_csv(path)


# --- Kalibr YAML --------------------------------------------------------------------------------------


def test_camchain_reads_camera(tmp_path):
    camera = read_camchain(write(tmp_path, "camchain.yaml", CAMCHAIN))
    assert isinstance(camera, CameraModel)
    assert camera.distortion_model == "radtan" and camera.resolution == (752, 480)
    assert camera.intrinsics.tolist() == [458.654, 457.296, 367.215, 248.375]
    assert camera.distortion_coeffs.dtype == F64
    assert read_camchain(write(tmp_path, "f32.yaml", CAMCHAIN), dtype=torch.float32).intrinsics.dtype == torch.float32


def test_camchain_entry_extras_round_trip(tmp_path):
    T_cam_imu = some_poses(3)[1]
    text = camchain_with(T_cam_imu=T_cam_imu.tolist(), timeshift_cam_imu=-0.0021, line_delay=3.0e-5, rostopic="/cam0/image_raw")
    text += (
        "cam1:\n  camera_model: pinhole\n  intrinsics: [1, 1, 0, 0]\n"
        "  distortion_model: none\n  distortion_coeffs: []\n  resolution: [10, 10]\n"
    )
    entry = read_camchain_entry(write(tmp_path, "camchain.yaml", text))
    assert torch.equal(entry.T_cam_imu, T_cam_imu)
    assert (entry.timeshift_cam_imu, entry.line_delay) == (-0.0021, 3.0e-5)
    assert entry.raw["rostopic"] == "/cam0/image_raw"
    assert read_camchain(tmp_path / "camchain.yaml", "cam1").distortion_model == "none"

    out = tmp_path / "out" / "camchain.yaml"
    out.parent.mkdir()
    write_yaml_atomic(out, {"cam0": entry.to_kalibr()})
    again = read_camchain_entry(out)
    assert torch.equal(again.T_cam_imu, T_cam_imu)  # floats are written to round-trip exactly
    assert (again.timeshift_cam_imu, again.line_delay, again.raw["rostopic"]) == (-0.0021, 3.0e-5, "/cam0/image_raw")
    assert again.camera.to_kalibr() == entry.camera.to_kalibr()
    assert list(again.raw)[:5] == ["camera_model", "intrinsics", "distortion_model", "distortion_coeffs", "resolution"]


def test_a_negative_line_delay_is_read_back(tmp_path):
    # calibrate --rolling-shutter writes the line delay it fits, of either sign (EuRoC imu_april's global
    # shutter: -2.57e-7 s/row); the reader had refused it, so that fuse --camera could not take the output.
    entry = read_camchain_entry(write(tmp_path, "camchain.yaml", camchain_with(line_delay=-2.571407096138409e-07)))
    assert entry.line_delay == -2.571407096138409e-07
    CameraRig(entry.camera, torch.eye(4, dtype=F64), line_delay=entry.line_delay)


def test_a_hand_made_transform_is_read_as_the_nearest_rotation(tmp_path):
    # Four digits per entry pass the reader's 1e-3, but not the 1e-6 that CameraRig requires of its
    # T_cam_imu: the reader gives the nearest rotation, so that the rig takes what it read.
    T = exp_se3(torch.tensor([0.05, -0.02, 0.01, 0.3, -0.2, 1.5], dtype=F64))
    rounded = torch.round(T * 1e4) / 1e4
    entry = read_camchain_entry(write(tmp_path, "camchain.yaml", camchain_with(T_cam_imu=rounded.tolist())))
    rotation = entry.T_cam_imu[:3, :3]
    assert (rotation.T @ rotation - torch.eye(3, dtype=F64)).abs().max() < 1e-12 and torch.linalg.det(rotation) > 0
    assert (entry.T_cam_imu - rounded).abs().max() < 1e-4 and torch.equal(entry.T_cam_imu[:, 3], rounded[:, 3])
    CameraRig(entry.camera, entry.T_cam_imu)
    assert torch.equal(read_transform(write(tmp_path, "reference.yaml", yaml.safe_dump({"T_cam_imu": T.tolist()}))), T)


def test_camchain_entry_without_extras(tmp_path):
    entry = read_camchain_entry(write(tmp_path, "camchain.yaml", CAMCHAIN))
    assert (entry.T_cam_imu, entry.timeshift_cam_imu, entry.line_delay) == (None, None, None)
    assert "T_cam_imu" not in entry.to_kalibr()
    updated = CamchainEntry(entry.camera, torch.eye(4, dtype=F64), 0.001, None, entry.raw)
    assert updated.to_kalibr()["T_cam_imu"][3] == [0.0, 0.0, 0.0, 1.0]
    assert updated.to_kalibr()["timeshift_cam_imu"] == 0.001


@pytest.mark.parametrize(
    "text, line, error, patterns",
    [
        ("cam0:\n\tcamera_model: pinhole\n", 2, InputFileError, ["invalid YAML", "cannot start any token"]),
        (CAMCHAIN.replace("[752, 480]", "[752, 480"), 7, InputFileError, ["invalid YAML", "flow sequence"]),
        (CAMCHAIN.replace("  resolution", "   resolution"), 6, InputFileError, ["invalid YAML"]),
        (CAMCHAIN + "  intrinsics: [1, 1, 1, 1]\n", 7, InputFileError, ["duplicate key 'cam0.intrinsics'", "first on line 3"]),
        ("- cam0\n- cam1\n", 1, InputFileError, ["must hold a YAML mapping", "list"]),
        ("cam0:\n  rostopic: /cam\x070\n", 2, InputFileError, ["invalid YAML", "special characters", r"U\+0007"]),
        (CAMCHAIN.replace("cam0", "cam1"), None, InputFileError, ["no camera 'cam0'", "cameras are cam1"]),
        ("cam0: [1, 2]\n", 1, CameraFileError, ["cam0 must be a mapping"]),
        (
            CAMCHAIN.replace("  intrinsics: [458.654, 457.296, 367.215, 248.375]\n", ""),
            1,
            CameraFileError,
            ["cam0: Kalibr camera entry is missing 'intrinsics'"],
        ),
        (CAMCHAIN.replace("pinhole", "omni"), 2, CameraFileError, ["camera_model must be 'pinhole'", "omni"]),
        (CAMCHAIN.replace("radtan", "fov"), 4, CameraFileError, ["distortion_model must be one of", "fov"]),
        (CAMCHAIN.replace("radtan", "[radtan]"), 4, CameraFileError, ["distortion_model must be one of", r"\['radtan'\]"]),
        (CAMCHAIN + "  intrinsics_std: [.nan, 0.1, 0.1, 0.1]\n", 7, CameraFileError, [r"intrinsics_std\[0\] is nan", "copy cam0's"]),
        (CAMCHAIN.replace("367.215, 248.375", "367.215"), 3, CameraFileError, ["intrinsics must be a list of 4 numbers"]),
        (CAMCHAIN.replace("458.654", "-458.654"), 3, CameraFileError, ["intrinsics", "fu, fv > 0"]),
        (CAMCHAIN.replace(", 1.76187114e-05", ""), 5, CameraFileError, ["distortion_coeffs for 'radtan'"]),
        (CAMCHAIN.replace("[752, 480]", "[752.5, 480]"), 6, CameraFileError, ["resolution must be two positive integers"]),
        (CAMCHAIN + "  T_cam_imu: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]\n", 7, CameraFileError, ["T_cam_imu must be a 4x4"]),
        (CAMCHAIN + "  T_cam_imu: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]\n", 7, CameraFileError, ["last row"]),
        (CAMCHAIN + "  T_cam_imu: [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n", 7, CameraFileError, ["rotation block"]),
        (CAMCHAIN + "  T_cam_imu: [[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n", 7, CameraFileError, ["determinant"]),
        (CAMCHAIN + "  T_cam_imu: [[1, 0, 0, .nan], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n", 7, CameraFileError, ["finite"]),
        (CAMCHAIN + "  line_delay: fast\n", 7, CameraFileError, ["line_delay must be a finite number"]),
        (CAMCHAIN + "  timeshift_cam_imu: soon\n", 7, CameraFileError, ["timeshift_cam_imu must be a finite number"]),
        (CAMCHAIN.replace("458.654", "1" + "0" * 400), 3, CameraFileError, ["intrinsics must be a list of 4 numbers", "finite"]),
        (CAMCHAIN + "  timeshift_cam_imu: 1" + "0" * 400 + "\n", 7, CameraFileError, ["timeshift_cam_imu must be a finite number"]),
        ("cam0: " + "[" * 3000 + "]" * 3000 + "\n", None, InputFileError, ["invalid YAML", "nested too deeply"]),
    ],
    ids=[
        "tab",
        "unclosed",
        "indent",
        "duplicate",
        "list",
        "control-character",
        "no-cam0",
        "not-mapping",
        "missing-key",
        "omni",
        "fov",
        "model-list",
        "extra-key-nan",
        "intrinsics-count",
        "negative-focal",
        "coefficient-count",
        "resolution",
        "T-rows",
        "T-last-row",
        "T-scaled",
        "T-reflection",
        "T-nan",
        "line-delay",
        "timeshift",
        "huge-intrinsic",
        "huge-timeshift",
        "deep",
    ],
)
def test_camchain_bad_input(tmp_path, text, line, error, patterns):
    path = write(tmp_path, "camchain.yaml", text)
    with raises_at(error, path, line, *patterns):
        read_camchain_entry(path)


def test_camchain_errors_are_both_kinds(tmp_path):
    path = write(tmp_path, "camchain.yaml", CAMCHAIN.replace("pinhole", "omni"))
    with pytest.raises(CameraModelError) as caught:
        read_camchain(path)
    assert isinstance(caught.value, InputFileError) and str(path) in str(caught.value)
    assert caught.value.line == 2


def test_imu_yaml_top_level_and_imu0(tmp_path):
    top = read_imu_yaml(write(tmp_path, "imu.yaml", IMU_YAML))
    assert top == ImuNoise(2.0e-3, 3.0e-3, 1.6968e-04, 1.9393e-05, 200.0)  # "3e-3" is a float, not YAML 1.1's string
    nested_text = "imu0:\n" + "".join("  " + line + "\n" for line in IMU_YAML.splitlines())
    assert read_imu_yaml(write(tmp_path, "imu_nested.yaml", nested_text)) == top
    assert read_imu_yaml(write(tmp_path, "imu1.yaml", nested_text.replace("imu0", "imu1")), imu="imu1") == top


@pytest.mark.parametrize(
    "change, line, patterns",
    [
        (
            ("gyroscope_noise_density: 1.6968e-04", "gyroscope_noise_density: -1.6968e-04"),
            4,
            ["gyroscope_noise_density must be positive"],
        ),
        (("accelerometer_random_walk: 3e-3", "accelerometer_random_walk: -3e-3"), 3, ["accelerometer_random_walk must be positive"]),
        (("update_rate: 200.0", "update_rate: 0"), 6, ["update_rate must be positive"]),
        (("update_rate: 200.0", "update_rate: fast"), 6, ["update_rate must be a number", "fast"]),
        (("update_rate: 200.0", "update_rate: .inf"), 6, ["update_rate must be a finite number"]),
        (("update_rate: 200.0", "update_rate: 1" + "0" * 400), 6, ["update_rate must be a number"]),
        (("gyroscope_random_walk: 1.9393e-05\n", ""), None, ["lacks gyroscope_random_walk"]),
    ],
    ids=["negative-gyro", "negative-walk", "zero-rate", "word", "inf", "huge", "missing"],
)
def test_imu_yaml_bad_values(tmp_path, change, line, patterns):
    path = write(tmp_path, "imu.yaml", IMU_YAML.replace(*change))
    with raises_at(ImuConfigFileError, path, line, *patterns):
        read_imu_yaml(path)
    with pytest.raises(ImuConfigError):
        read_imu_yaml(path)


def test_imu_yaml_nested_errors_name_entry(tmp_path):
    path = write(tmp_path, "imu.yaml", "imu0:\n  accelerometer_noise_density: 2.0e-3\n  rostopic: /imu0\n")
    with raises_at(ImuConfigFileError, path, 1, "imu0: ", "lacks accelerometer_random_walk"):
        read_imu_yaml(path)
    path = write(tmp_path, "broken.yaml", IMU_YAML.replace("update_rate: 200.0", "update_rate: [200.0"))
    with raises_at(InputFileError, path, 7, "invalid YAML", "flow sequence"):  # YAML's line: where it ran aground
        read_imu_yaml(path)


def test_read_yaml_and_transform(tmp_path):
    T = some_poses(5)[3]
    path = write(tmp_path, "reference.yaml", yaml.safe_dump({"T_cam_imu": T.tolist(), "timeshift_cam_imu": 0.0}))
    assert read_yaml(path)["timeshift_cam_imu"] == 0.0
    assert torch.equal(read_transform(path), T)
    with raises_at(InputFileError, path, None, "has no 'T_imu_cam'"):
        read_transform(path, "T_imu_cam")
    chain = write(tmp_path, "camchain.yaml", camchain_with(T_cam_imu=T.tolist()))
    assert torch.equal(read_transform(chain, camera="cam0"), T)


# --- Poses --------------------------------------------------------------------------------------------


def test_quaternion_order_euroc_and_tum(tmp_path):
    euroc = read_poses(write(tmp_path, "data.csv", "#timestamp [ns],p_x,p_y,p_z,q_w,q_x,q_y,q_z\n" + EUROC_POSE_ROW))
    tum = read_poses(write(tmp_path, "groundtruth.txt", "# t tx ty tz qx qy qz qw\n" + TUM_POSE_ROW))
    assert (euroc.format, tum.format) == ("euroc", "tum")
    for poses in (euroc, tum):
        assert poses.t_ns.tolist() == [1403715274302140000]
        assert torch.allclose(poses.T_world_body[0, :3, :3], R_Z90, atol=1e-15, rtol=0)
        assert poses.T_world_body[0, :3, 3].tolist() == [1.0, 2.0, 3.0]
        assert poses.T_world_body[0, 3].tolist() == [0.0, 0.0, 0.0, 1.0]
        # R_world_body maps the body's x axis onto the world's y axis.
        assert torch.allclose(
            poses.T_world_body[0, :3, :3] @ torch.tensor([1.0, 0, 0], dtype=F64), torch.tensor([0.0, 1, 0], dtype=F64), atol=1e-15
        )


_READ_POSES_ALONE = """
import sys
from torchspline.io import read_poses
poses = read_poses(sys.argv[1])
print(sorted(name for name in ("pytorch_kinematics", "matplotlib") if name in sys.modules), poses.T_world_body[0, 0, 1].item())
"""


def test_pose_files_are_read_without_importing_the_whole_pytorch_kinematics(tmp_path):
    # Its rotation conversions come from the module's file: a fresh process reads a TUM file with
    # neither the pytorch_kinematics package (its IK, URDF and SDF modules) nor matplotlib imported.
    path = write(tmp_path, "groundtruth.txt", "# t tx ty tz qx qy qz qw\n" + TUM_POSE_ROW)
    done = subprocess.run([sys.executable, "-c", _READ_POSES_ALONE, str(path)], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.split() == ["[]", str(R_Z90[0, 1].item())], done.stdout + done.stderr


def test_the_rotation_conversions_are_pytorch_kinematics_own(monkeypatch):
    from pytorch_kinematics.transforms import rotation_conversions as package_module

    load = _pytorch_kinematics.rotation_conversions
    load.cache_clear()
    monkeypatch.delitem(sys.modules, package_module.__name__)  # as in a process that never imported the package
    try:
        loaded = load()
        assert loaded is not package_module and loaded.__name__.startswith("torchspline.")
        assert Path(loaded.__file__) == Path(package_module.__file__)
        quaternion = torch.nn.functional.normalize(torch.randn(50, 4, generator=torch.Generator().manual_seed(3), dtype=F64), dim=-1)
        assert torch.equal(loaded.quaternion_to_matrix(quaternion), package_module.quaternion_to_matrix(quaternion))
        matrix = package_module.quaternion_to_matrix(quaternion)
        assert torch.equal(loaded.matrix_to_quaternion(matrix), package_module.matrix_to_quaternion(matrix))
        # Where the file is not found, the package's own import.
        load.cache_clear()
        monkeypatch.setattr(_pytorch_kinematics.importlib.util, "find_spec", lambda name: None)
        assert load().__name__ == package_module.__name__
    finally:
        load.cache_clear()


def test_write_tum_quaternion_order(tmp_path):
    T = torch.eye(4, dtype=F64).unsqueeze(0)
    T[0, :3, :3] = R_Z90
    T[0, :3, 3] = torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    path = tmp_path / "trajectory.txt"
    write_tum(path, torch.tensor([0.5], dtype=F64), T, start_ns=1_000_000_000)
    header, row = path.read_text().splitlines()
    assert header.startswith("#")
    fields = row.split()
    assert fields[0] == "1.500000000"
    values = [float(v) for v in fields[1:]]
    assert values[:3] == [1.0, 2.0, 3.0]
    assert values[3:] == pytest.approx([0.0, 0.0, SIN45, SIN45], abs=1e-15)  # x, y, z, w
    # A rotation whose quaternion has w < 0 as computed is written with w >= 0.
    T[0, :3, :3] = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=F64))  # 180 degrees about z
    write_tum(path, torch.tensor([0.5], dtype=F64), T)
    assert [float(v) for v in path.read_text().splitlines()[1].split()[4:]] == [0.0, 0.0, 1.0, 0.0]


def test_write_tum_keeps_nanoseconds_and_reads_back_exactly(tmp_path):
    # TUM's first column is decimal seconds; write_tum gives start_ns + round(t_s * 1e9) with 9 decimals,
    # so 123 ns after 0.5 s is written as such and read_poses gives the very nanoseconds back.
    start_ns = 1403715274302140000
    T = torch.eye(4, dtype=F64).repeat(2, 1, 1)
    path = tmp_path / "trajectory.txt"
    write_tum(path, torch.tensor([0.5, 0.500000123], dtype=F64), T, start_ns=start_ns)
    assert [line.split()[0] for line in path.read_text().splitlines()[1:]] == ["1403715274.802140000", "1403715274.802140123"]
    assert read_poses(path).t_ns.tolist() == [start_ns + 500_000_000, start_ns + 500_000_123]


def test_tum_seconds_parsed_exactly(tmp_path):
    text = (
        "1403715274.30214 0 0 0 0 0 0 1\n1403715274.3071400005 0 0 0 0 0 0 1\n"
        "1403715274.3071400015 0 0 0 0 0 0 1\n1403715274.312140001 0 0 0 0 0 0 1\n"
    )
    poses = read_poses(write(tmp_path, "groundtruth.txt", text))
    # Nanoseconds from the decimal text; sub-nanosecond digits round half to even.
    assert poses.t_ns.tolist() == [1403715274302140000, 1403715274307140000, 1403715274307140002, 1403715274312140001]
    assert int(float("1403715274.30214") * 1e9) != 1403715274302140000  # what float multiplication would give


@pytest.mark.parametrize("seconds", ["1e999999", "-1e999999", "1e31", "9.3e9"])
def test_tum_seconds_beyond_int64_nanoseconds_name_the_line(tmp_path, seconds):
    # 1e999999 overflowed the decimal scaling itself (decimal.Overflow, not a ValueError: a traceback).
    path = write(tmp_path, "groundtruth.txt", f"0 0 0 0 0 0 0 1\n{seconds} 0 0 0 0 0 0 1\n")
    with raises_at(InputFileError, path, 2, "within int64 nanoseconds", seconds):
        read_poses(path)


def test_euroc_and_tum_give_same_poses(tmp_path):
    T = some_poses()
    t_ns = 1403715274302140000 + 5_000_000 * torch.arange(len(T)) + 7
    euroc = read_poses(write(tmp_path, "data.csv", euroc_poses_text(t_ns, T)))
    assert euroc.format == "euroc"
    assert torch.equal(euroc.t_ns, t_ns)
    assert pose_error(euroc.T_world_body, T) < 1e-14

    start_ns = int(t_ns[0])
    path = tmp_path / "trajectory.txt"
    write_tum(path, relative_seconds(euroc.t_ns, start_ns), euroc.T_world_body, start_ns=start_ns)
    tum = read_poses(path)
    assert tum.format == "tum"
    assert torch.equal(tum.t_ns, euroc.t_ns)
    assert pose_error(tum.T_world_body, euroc.T_world_body) < 1e-14
    gzipped = write(tmp_path, "trajectory.txt.gz", path.read_bytes(), compress=True)
    assert_same(read_poses(gzipped), tum)


@pytest.mark.parametrize(
    "text, line, patterns",
    [
        ("1403715274302140000,1,2,3,1,0,0\n", 1, ["expected a EuRoC ground-truth row", "or a TUM row", "got 7 comma-separated"]),
        ("1.4037e18,1,2,3,1,0,0,0\n", 1, ["EuRoC", "starting with '1.4037e18'"]),
        ("1 2 3 4 0 0 0\n", 1, ["got 7 whitespace-separated"]),
        ("1 2 3 4 0 0 0 1\n2 2 3 4 0 0 0 1 9\n", 2, ["expected 8 numeric columns", "got 9"]),
        ("1,2,3,4,1,0,0,0\n2,2,3,4,1,0,0\n", 2, ["expected at least 8 numeric columns", "got 7"]),
        ("1,2,3,4,1,0,0,0\n2,2,3,x,1,0,0,0\n", 2, [r"column 4 \(p_z\)"]),
        ("1 2 3 4 0 0 0 1\n2 2 3 nan 0 0 0 1\n", 2, [r"column 4 \(tz\)", "finite"]),
        ("1 2 3 4 0 0 0 1\nnan 2 3 4 0 0 0 1\n", 2, [r"column 1 \(t\)", "decimal"]),
        ("1 2 3 4 0 0 0 1\n1e30 2 3 4 0 0 0 1\n", 2, [r"column 1 \(t\)", "int64"]),
        ("1 2 3 4 0 0 0 1\n2 2 3 4 0 0 0 2\n", 2, ["unit norm", "qx, qy, qz, qw"]),
        ("1,2,3,4,1,0,0,0\n2,2,3,4,0,0,0,0\n", 2, ["unit norm", "q_w, q_x, q_y, q_z"]),
        ("1 2 3 4 0 0 0 1\n1.0 2 3 4 0 0 0 1\n", 2, ["strictly increasing"]),
        ("5,2,3,4,1,0,0,0\n4,2,3,4,1,0,0,0\n", 2, ["strictly increasing", "4 ns after 5 ns"]),
    ],
    ids=[
        "euroc-short",
        "euroc-float-time",
        "tum-short",
        "tum-long",
        "euroc-short-later",
        "word",
        "tum-nan",
        "tum-nan-time",
        "tum-huge-time",
        "tum-norm",
        "euroc-zero-quaternion",
        "tum-repeat",
        "euroc-backwards",
    ],
)
def test_poses_bad_input(tmp_path, text, line, patterns):
    path = write(tmp_path, "poses.txt", "# header\n" + text)
    with raises_at(InputFileError, path, line + 1, *patterns):
        read_poses(path)


def test_write_tum_rejects_bad_arguments(tmp_path):
    T = some_poses(3)
    path = tmp_path / "trajectory.txt"
    with pytest.raises(ShapeError, match="T_world_body"):
        write_tum(path, torch.zeros(3, dtype=F64), T[:, :3])
    with pytest.raises(ShapeError, match="t_s"):
        write_tum(path, torch.zeros(2, dtype=F64), T)
    with pytest.raises(ShapeError, match="float64"):
        write_tum(path, torch.zeros(3), T)
    bad = T.clone()
    bad[1, 0, 3] = float("nan")
    with raises_at(OutputFileError, path, None, "T_world_body must be finite", "index 1"):
        write_tum(path, torch.zeros(3, dtype=F64), bad)
    assert not path.exists()


# --- Atomic YAML writing ------------------------------------------------------------------------------


def test_write_yaml_atomic_plain_values(tmp_path):
    import numpy as np

    path = tmp_path / "result.yaml"
    data = {
        "T_cam_imu": torch.eye(4, dtype=F64),
        "timeshift_cam_imu": torch.tensor(0.1 + 0.2, dtype=F64),
        "resolution": (752, 480),
        "rate": np.float32(200.0),
        "count": np.int64(3),
        "nested": {"flag": True, "name": "cam0", "none": None, "values": [1, 2.5]},
    }
    write_yaml_atomic(path, data)
    text = path.read_text()
    assert "- [1.0, 0.0, 0.0, 0.0]" in text  # rows of a matrix in flow style, as Kalibr writes them
    loaded = yaml.safe_load(text)
    assert list(loaded) == list(data)
    assert loaded["T_cam_imu"] == torch.eye(4, dtype=F64).tolist()
    assert loaded["timeshift_cam_imu"] == 0.1 + 0.2  # shortest round-trip repr: exact
    assert loaded["resolution"] == [752, 480] and loaded["rate"] == 200.0 and loaded["count"] == 3
    assert loaded["nested"] == {"flag": True, "name": "cam0", "none": None, "values": [1, 2.5]}
    assert type(loaded["count"]) is int
    # What an input camchain may hold under keys kept as they came (dates, !!binary, !!set): written back.
    kept = {"on": datetime.date(2024, 5, 1), "at": datetime.datetime(2024, 5, 1, 12, 30), "blob": b"\x00\x01", "tags": {"a", "b"}}
    write_yaml_atomic(path, {"cam0": kept})
    assert yaml.safe_load(path.read_text()) == {"cam0": kept}


@pytest.mark.parametrize(
    "bad, patterns",
    [
        ({"a": {"b": [1.0, float("nan")]}}, [r"a\.b\[1\] is nan", "finite"]),
        ({"T": torch.tensor([[1.0, float("inf")]])}, [r"T\[0\]\[1\] is inf"]),
        ({"a": object()}, ["a is a object"]),
        ({"a": {1.5: 2}}, ["key of type float"]),
        ([1, 2], ["must be a mapping"]),
    ],
    ids=["nan", "inf-tensor", "object", "key", "list"],
)
def test_write_yaml_atomic_failure_keeps_existing_file(tmp_path, bad, patterns):
    path = tmp_path / "result.yaml"
    path.write_text("old: content\n")
    with raises_at(OutputFileError, path, None, *patterns):
        write_yaml_atomic(path, bad)
    assert path.read_text() == "old: content\n"
    assert sorted(os.listdir(tmp_path)) == ["result.yaml"]  # no temporary file left behind


def test_write_yaml_atomic_os_errors(tmp_path):
    with raises_at(OutputFileError, tmp_path / "missing" / "result.yaml", None, "cannot create"):
        write_yaml_atomic(tmp_path / "missing" / "result.yaml", {"a": 1})
    folder = tmp_path / "result.yaml"
    folder.mkdir()
    with raises_at(OutputFileError, folder, None, "cannot be written"):
        write_yaml_atomic(folder, {"a": 1})
    assert folder.is_dir() and os.listdir(tmp_path) == ["result.yaml"]


def test_write_yaml_atomic_replaces_and_keeps_mode(tmp_path):
    path = tmp_path / "result.yaml"
    path.write_text("old: content\n")
    path.chmod(0o640)
    write_yaml_atomic(path, {"new": 1})
    assert yaml.safe_load(path.read_text()) == {"new": 1}
    assert path.stat().st_mode & 0o777 == 0o640


# --- The real EuRoC files (../shared/data/euroc, skipped where absent) -------------------------------


@pytest.fixture(scope="module")
def euroc() -> Path:
    if not EUROC.is_dir():
        pytest.skip(f"EuRoC sample data not found at {EUROC.resolve()} (the shared data folder next to the repository)")
    return EUROC


@pytest.mark.slow
def test_real_imu_april(euroc):
    samples = read_imu_csv(euroc / "imu_april" / "imu0.csv.gz")
    assert samples.t_ns.shape == (14374,)
    assert samples.gyroscope.shape == samples.accelerometer.shape == (14374, 3)
    rate = 1e9 / (samples.t_ns[1:] - samples.t_ns[:-1]).double().median().item()
    assert rate == pytest.approx(200.0, rel=1e-3)
    assert samples.accelerometer.norm(dim=-1).median().item() == pytest.approx(9.81, abs=0.5)

    frames = read_corners_csv(euroc / "imu_april" / "cam0_corners.csv.gz")
    assert frames.t_ns.shape == (1416,)
    assert int(frames.mask.sum()) == 179524
    assert frames.pixels.shape[:2] == frames.mask.shape == (1416, frames.mask.sum(-1).max().item())
    assert frames.points_target[..., 2].abs().max().item() == 0.0  # the grid is the target's z = 0 plane
    assert samples.t_ns[0] <= frames.t_ns[0] + 50_000_000 and frames.t_ns[-1] <= samples.t_ns[-1] + 50_000_000
    observations = frames.to_observations(int(samples.t_ns[0]))
    assert observations.t_cam_s.dtype == F64 and observations.t_cam_s[-1].item() == pytest.approx(72, abs=2)


@pytest.mark.slow
def test_real_kalibr_files(euroc):
    entry = read_camchain_entry(euroc / "imu_april" / "camchain.yaml")
    assert entry.camera.distortion_model == "radtan" and entry.camera.resolution == (752, 480)
    assert entry.camera.intrinsics.tolist() == [458.654, 457.296, 367.215, 248.375]
    noise = read_imu_yaml(euroc / "imu_april" / "imu.yaml")
    assert noise == ImuNoise(2.0e-3, 3.0e-3, 1.6968e-04, 1.9393e-05, 200.0)
    T_cam_imu = read_transform(euroc / "imu_april" / "reference.yaml")
    assert T_cam_imu.shape == (4, 4) and T_cam_imu[0, 3].item() == 0.06522290953553112
    assert read_yaml(euroc / "imu_april" / "reference.yaml")["timeshift_cam_imu"] == 0.0


@pytest.mark.slow
def test_real_v1_01_easy(euroc):
    samples = read_imu_csv(euroc / "V1_01_easy" / "imu0.csv.gz")
    assert samples.t_ns.shape == (29120,)
    truth = read_poses(euroc / "V1_01_easy" / "groundtruth.txt.gz")
    assert truth.format == "tum"
    assert truth.t_ns[0].item() == 1403715274302140000  # "1403715274.30214", exactly
    assert (truth.t_ns[0] - samples.t_ns[0]).item() * 1e-9 == pytest.approx(1.0, abs=0.05)
    rotation = truth.T_world_body[:, :3, :3]
    identity = torch.eye(3, dtype=F64).expand_as(rotation)
    assert (rotation.transpose(-1, -2) @ rotation - identity).abs().max().item() < 1e-12


def test_imu_measurements_select_keeps_rows_and_mask():
    t = torch.arange(6, dtype=torch.float64) * 0.005
    data = ImuMeasurements(
        t, torch.randn(6, 3, dtype=torch.float64), torch.randn(6, 3, dtype=torch.float64), torch.tensor([1, 1, 0, 1, 0, 1]).bool()
    )
    part = data.select(slice(2, 5))
    assert torch.equal(part.t_s, t[2:5]) and torch.equal(part.gyroscope, data.gyroscope[2:5])
    assert torch.equal(part.accelerometer, data.accelerometer[2:5]) and part.mask.tolist() == [False, True, False]
    assert ImuMeasurements(t, data.gyroscope, data.accelerometer).select(t > 0.01).mask is None


def test_imu_measurements_present_drops_the_absent_samples():
    t = torch.arange(6, dtype=torch.float64) * 0.005
    mask = torch.tensor([1, 1, 0, 1, 0, 1]).bool()
    data = ImuMeasurements(t, torch.randn(6, 3, dtype=torch.float64), torch.randn(6, 3, dtype=torch.float64), mask)
    kept = data.present()
    assert kept.mask is None and torch.equal(kept.t_s, t[mask])
    assert torch.equal(kept.gyroscope, data.gyroscope[mask]) and torch.equal(kept.accelerometer, data.accelerometer[mask])
    unmasked = ImuMeasurements(t, data.gyroscope, data.accelerometer)
    assert unmasked.present() is unmasked
    batched = ImuMeasurements(t.expand(2, 6), data.gyroscope.expand(2, 6, 3), data.accelerometer.expand(2, 6, 3), mask.expand(2, 6))
    with pytest.raises(ShapeError, match=r"unbatched samples.*\(2, 6\)"):
        batched.present()


def test_imu_measurements_between_keeps_the_present_samples_in_the_interval():
    t = torch.arange(6, dtype=torch.float64) * 0.005
    mask = torch.tensor([1, 1, 0, 1, 0, 1]).bool()
    data = ImuMeasurements(t, torch.randn(6, 3, dtype=torch.float64), torch.randn(6, 3, dtype=torch.float64), mask)
    window = data.between(0.005, 0.02)  # both ends inclusive: samples 1 to 4, of which 2 and 4 absent
    assert window.mask is None and window.t_s.tolist() == [t[1].item(), t[3].item()]
    assert torch.equal(window.gyroscope, data.gyroscope[[1, 3]]) and torch.equal(window.accelerometer, data.accelerometer[[1, 3]])
    assert ImuMeasurements(t, data.gyroscope, data.accelerometer).between(0.005, 0.02).t_s.numel() == 4
    assert data.between(0.1, 0.2).t_s.numel() == 0
    batched = ImuMeasurements(t.expand(2, 6), data.gyroscope.expand(2, 6, 3), data.accelerometer.expand(2, 6, 3))
    with pytest.raises(ShapeError, match=r"unbatched samples.*\(2, 6\)"):
        batched.between(0.0, 1.0)
