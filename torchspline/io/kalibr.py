"""Kalibr's YAML files: camchains (``camchain.yaml``) and IMU noise configurations (``imu.yaml``).

A camchain maps camera names (``cam0``, ``cam1``, ...) to entries with ``camera_model`` (``pinhole``),
``intrinsics: [fu, fv, pu, pv]``, ``distortion_model`` (``radtan``, ``equidistant`` or ``none``),
``distortion_coeffs`` and ``resolution: [width, height]``, and optionally ``T_cam_imu`` (4x4, maps IMU-frame
points into the camera frame), ``timeshift_cam_imu`` (seconds, ``t_imu = t_cam + timeshift_cam_imu``)
and ``line_delay`` (seconds per image row of a rolling shutter). An ``imu.yaml`` holds
``accelerometer_noise_density``, ``accelerometer_random_walk``, ``gyroscope_noise_density``,
``gyroscope_random_walk`` and ``update_rate``, at the top level or under ``imu0:``.

YAML is read with PyYAML's safe loader, with one change: numbers in exponent notation without a dot or
without an exponent sign (``2e-3``, ``1.0e5``), which YAML 1.1 reads as strings, are read as floats (as
YAML 1.2 and Kalibr's own writers mean them). Duplicate keys at the top two levels are rejected.
Errors name the file and the line of the offending key where there is one.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import numbers
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import yaml

from .._validation import as_finite_float, rigid_transform_problem
from ..camera import CameraModel, CameraModelError
from ..imu import ImuConfigError, ImuNoise
from ..lie import nearest_rotation
from ._text import PathLike, display_name, read_text
from .errors import CameraFileError, ImuConfigFileError, InputFileError, OutputFileError
from .output import to_plain

__all__ = ["CamchainEntry", "read_yaml", "read_camchain", "read_camchain_entry", "read_transform", "read_imu_yaml"]

# Tolerance on a transform read from a file (Kalibr writes 10-16 digits; hand-made files fewer).
_ROTATION_TOLERANCE = 1e-3
_NOISE_KEYS = tuple(field.name for field in dataclasses.fields(ImuNoise))


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``2e-3`` and ``1.0e5`` as floats."""


_Loader.yaml_implicit_resolvers = {key: list(value) for key, value in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


class _Document:
    """A YAML mapping read from a file, with the line of each key at the top two levels."""

    def __init__(self, name: str, data: dict[str, Any], lines: dict[tuple[str, ...], int]) -> None:
        self.name = name
        self.data = data
        self.lines = lines

    def line(self, *keys: str) -> int | None:
        return self.lines.get(keys)


def _key_lines(node: yaml.Node, name: str, prefix: tuple[str, ...], lines: dict[tuple[str, ...], int]) -> None:
    if not isinstance(node, yaml.MappingNode) or len(prefix) >= 2:
        return
    for key_node, value_node in node.value:
        if not isinstance(key_node, yaml.ScalarNode):
            continue
        key = (*prefix, str(key_node.value))
        line = key_node.start_mark.line + 1
        if key in lines:
            raise InputFileError(name, f"duplicate key {'.'.join(key)!r} (first on line {lines[key]})", line=line)
        lines[key] = line
        _key_lines(value_node, name, key, lines)


def _load(path: PathLike) -> _Document:
    name = display_name(path)
    text = read_text(path)
    lines: dict[tuple[str, ...], int] = {}
    try:
        loader = _Loader(text)  # the reader rejects non-printable characters here
        try:
            node = loader.get_single_node()
            if node is not None:
                _key_lines(node, name, (), lines)
            data = None if node is None else loader.construct_document(node)
        finally:
            loader.dispose()
    except yaml.MarkedYAMLError as error:
        mark = error.problem_mark or error.context_mark
        problem = "; ".join(part for part in (error.context, error.problem) if part)
        raise InputFileError(name, f"invalid YAML: {problem}", line=None if mark is None else mark.line + 1) from None
    except yaml.reader.ReaderError as error:
        line = text.count("\n", 0, error.position) + 1
        code = error.character if isinstance(error.character, int) else ord(error.character)
        raise InputFileError(name, f"invalid YAML: {error.reason} (U+{code:04X})", line=line) from None
    except yaml.YAMLError as error:
        raise InputFileError(name, f"invalid YAML: {error}") from None
    except RecursionError:
        raise InputFileError(name, "invalid YAML: nested too deeply to read") from None
    if data is None:
        raise InputFileError(name, "holds no YAML document, only comments or blank lines")
    if not isinstance(data, dict):
        raise InputFileError(name, f"must hold a YAML mapping (key: value lines), got a {type(data).__name__}", line=1)
    return _Document(name, data, lines)


def read_yaml(path: PathLike) -> dict[str, Any]:
    """Read a YAML file holding a mapping, e.g. a camchain or a reference calibration.

    Args:
        path: the file, plain or gzip-compressed.

    Returns:
        The mapping as PyYAML's safe loader builds it (with ``2e-3`` read as a float).

    Raises:
        InputFileError: a missing, empty, binary or corrupt file, invalid YAML (with YAML's line), a
            duplicate key at the top two levels, or a document that is not a mapping.

    Example:
        >>> import pathlib, tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = pathlib.Path(folder) / "imu.yaml"
        ...     _ = path.write_text("update_rate: 200.0\\ngyroscope_noise_density: 1.7e-4\\nrostopic: /imu0\\n")
        ...     read_yaml(path)
        {'update_rate': 200.0, 'gyroscope_noise_density': 0.00017, 'rostopic': '/imu0'}
    """
    return _load(path).data


def _leading_key(message: str, keys: Mapping[str, Any]) -> str | None:
    """The key a sensor model's message is about: its messages start with the key's name."""
    matches = [key for key in keys if isinstance(key, str) and re.match(rf"{re.escape(key)}\b", message)]
    return max(matches, key=len) if matches else None


def _is_number(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(as_finite_float(value))


def _transform(document: _Document, keys: tuple[str, ...], error: type[InputFileError]) -> torch.Tensor:
    """The 4x4 rigid transform at ``keys`` of ``document``, checked."""
    value: Any = document.data
    for key in keys:
        value = value[key]
    name = ".".join(keys)
    line = document.line(*keys)
    rows_ok = isinstance(value, list) and len(value) == 4 and all(isinstance(row, list) and len(row) == 4 for row in value)
    if not rows_ok or not all(_is_number(v) for row in value for v in row):
        raise error(document.name, f"{name} must be a 4x4 matrix of finite numbers (four rows of four), got {value!r}", line)
    matrix = torch.tensor(value, dtype=torch.float64)
    problem = rigid_transform_problem(matrix, _ROTATION_TOLERANCE)
    if problem is not None:
        raise error(document.name, f"{name} {problem}", line)
    if rigid_transform_problem(matrix) is not None:
        # A hand-made file's few digits: the nearest rotation, as orthonormal as CameraRig and ImuModel
        # require theirs.
        matrix[:3, :3] = nearest_rotation(matrix[:3, :3])
    return matrix


def read_transform(path: PathLike, key: str = "T_cam_imu", *, camera: str | None = None) -> torch.Tensor:
    """Read one 4x4 rigid transform from a YAML file, e.g. a reference calibration's ``T_cam_imu``.

    Args:
        path: the file, plain or gzip-compressed.
        key: the transform's key.
        camera: the camchain entry holding ``key`` (``"cam0"``), or None for the top level.

    Returns:
        The transform as written, float64 ``(4, 4)``; a rotation block not orthonormal within 1e-6 (a
        hand-made file's few digits) is replaced by the nearest rotation, as the models require.

    Raises:
        InputFileError: as :func:`read_yaml`; the key or camera missing; or a value that is not four rows
            of four finite numbers with last row ``[0, 0, 0, 1]`` and a rotation block orthonormal within
            1e-3 with determinant +1.

    Example:
        >>> import pathlib, tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = pathlib.Path(folder) / "reference.yaml"
        ...     _ = path.write_text("T_cam_imu: [[0, -1, 0, 0.1], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\\n")
        ...     read_transform(path)[:3, 3]
        tensor([0.1000, 0.0000, 0.0000], dtype=torch.float64)
    """
    document = _load(path)
    keys = (key,) if camera is None else (camera, key)
    holder = document.data if camera is None else _camera_mapping(document, camera)
    if key not in holder:
        where = "" if camera is None else f" under {camera!r}"
        raise InputFileError(document.name, f"has no {key!r}{where}", document.line(*keys[:-1]) if camera else None)
    return _transform(document, keys, InputFileError)


def _camera_mapping(document: _Document, camera: str) -> dict[str, Any]:
    if camera not in document.data:
        cameras = [key for key in document.data if isinstance(key, str) and re.fullmatch(r"cam\d+", key)]
        listed = f"its cameras are {', '.join(cameras)}" if cameras else f"its keys are {', '.join(map(str, document.data))}"
        raise InputFileError(document.name, f"has no camera {camera!r}; {listed}")
    entry = document.data[camera]
    if not isinstance(entry, dict):
        raise CameraFileError(document.name, f"{camera} must be a mapping of camera keys, got {entry!r}", document.line(camera))
    return entry


@dataclass
class CamchainEntry:
    """One camera of a Kalibr camchain, with the camera-IMU calibration it may carry.

    Attributes:
        camera: the camera model (intrinsics ``(4,)``).
        T_cam_imu: maps IMU-frame points into the camera frame, float64 ``(4, 4)``, or None where absent.
        timeshift_cam_imu: seconds, ``t_imu = t_cam + timeshift_cam_imu``, or None where absent.
        line_delay: rolling-shutter readout time per image row, seconds, or None where absent.
        raw: the entry as read, every key included (``rostopic``, ``cam_overlaps``, ...).
    """

    camera: CameraModel
    T_cam_imu: torch.Tensor | None = None
    timeshift_cam_imu: float | None = None
    line_delay: float | None = None
    raw: dict[str, Any] | None = None

    def to_kalibr(self) -> dict[str, Any]:
        """The entry as a camchain mapping, ready for :func:`~torchspline.io.write_yaml_atomic`.

        Starts from ``raw`` (so keys this class does not model come back unchanged, in their order) and
        writes the camera, ``T_cam_imu`` (four rows of four floats), ``timeshift_cam_imu`` and
        ``line_delay`` over it; a field that is None is left out.

        Returns:
            A mapping of plain Python values.

        Example:
            >>> entry = CamchainEntry(CameraModel(torch.tensor([500.0, 500.0, 320.0, 240.0], dtype=torch.float64),
            ...                       resolution=(640, 480)), timeshift_cam_imu=0.002, raw={"rostopic": "/cam0"})
            >>> for key, value in entry.to_kalibr().items():
            ...     print(f"{key}: {value}")
            rostopic: /cam0
            camera_model: pinhole
            intrinsics: [500.0, 500.0, 320.0, 240.0]
            distortion_model: none
            distortion_coeffs: []
            resolution: [640, 480]
            timeshift_cam_imu: 0.002
        """
        entry = copy.deepcopy(self.raw) if self.raw else {}
        entry.update(self.camera.to_kalibr())
        optional = {
            "T_cam_imu": None if self.T_cam_imu is None else self.T_cam_imu.detach().cpu().double().tolist(),
            "timeshift_cam_imu": None if self.timeshift_cam_imu is None else float(self.timeshift_cam_imu),
            "line_delay": None if self.line_delay is None else float(self.line_delay),
        }
        for key, value in optional.items():
            if value is None:
                entry.pop(key, None)
            else:
                entry[key] = value
        return entry


def _seconds(document: _Document, camera: str, key: str) -> float | None:
    entry = document.data[camera]
    if key not in entry:
        return None
    value = entry[key]
    if not _is_number(value):
        line = document.line(camera, key)
        raise CameraFileError(document.name, f"{camera}: {key} must be a finite number of seconds, got {value!r}", line)
    return float(value)


def read_camchain_entry(path: PathLike, camera: str = "cam0", *, dtype: torch.dtype = torch.float64) -> CamchainEntry:
    """Read one camera of a Kalibr camchain, with its ``T_cam_imu``, ``timeshift_cam_imu`` and ``line_delay``.

    Args:
        path: the camchain, plain or gzip-compressed.
        camera: the entry to read.
        dtype: floating-point dtype of the camera's intrinsics and coefficients.

    Returns:
        The entry; :meth:`CamchainEntry.to_kalibr` gives it back for writing.

    Raises:
        InputFileError: as :func:`read_yaml`, or no entry ``camera``.
        CameraFileError: (an :class:`InputFileError` and a :class:`~torchspline.CameraModelError`) an entry
            :meth:`~torchspline.CameraModel.from_kalibr` rejects (missing keys, a camera model other than
            pinhole, an unknown distortion model, wrong counts or values), or a bad ``T_cam_imu`` (as in
            :func:`read_transform`), ``timeshift_cam_imu`` or ``line_delay`` (not a finite number); with the line of the
            offending key, or of the entry.

    Example:
        >>> import pathlib, tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = pathlib.Path(folder) / "camchain.yaml"
        ...     _ = path.write_text("cam0:\\n  camera_model: pinhole\\n  intrinsics: [458.654, 457.296, 367.215, 248.375]\\n"
        ...                         "  distortion_model: radtan\\n  distortion_coeffs: [-0.2834, 0.0740, 0.0002, 1.8e-05]\\n"
        ...                         "  resolution: [752, 480]\\n  timeshift_cam_imu: 0.0\\n  rostopic: /cam0/image_raw\\n")
        ...     entry = read_camchain_entry(path)
        >>> entry.camera.distortion_model, entry.T_cam_imu, entry.timeshift_cam_imu, entry.raw["rostopic"]
        ('radtan', None, 0.0, '/cam0/image_raw')
    """
    document = _load(path)
    entry = _camera_mapping(document, camera)
    try:
        model = CameraModel.from_kalibr(entry, dtype=dtype)
    except CameraModelError as error:
        key = _leading_key(str(error), entry)
        line = document.line(camera, key) if key is not None else document.line(camera)
        raise CameraFileError(document.name, f"{camera}: {error}", line) from None
    T_cam_imu = _transform(document, (camera, "T_cam_imu"), CameraFileError) if "T_cam_imu" in entry else None
    _check_writable(document, camera, entry)
    return CamchainEntry(
        camera=model,
        T_cam_imu=T_cam_imu,
        timeshift_cam_imu=_seconds(document, camera, "timeshift_cam_imu"),
        # Of either sign: calibrate --rolling-shutter writes what it fits (EuRoC's global shutter, -2.6e-7
        # s/row), and a sensor read out from the bottom row up has a negative one.
        line_delay=_seconds(document, camera, "line_delay"),
        raw=copy.deepcopy(entry),
    )


def _check_writable(document: _Document, camera: str, entry: dict[str, Any]) -> None:
    """A CameraFileError where a key of the entry that torchspline does not read holds what its outputs
    cannot write back (a non-finite number, a key that is not a string): the outputs copy the entry's
    keys, and such a value had failed the writing after a whole calibration."""
    try:
        to_plain(entry, document.name)
    except OutputFileError as error:
        key = _leading_key(error.reason, entry)
        line = document.line(camera, key) if key is not None else document.line(camera)
        raise CameraFileError(document.name, f"{camera}.{error.reason} (the outputs copy {camera}'s keys as they came)", line) from None


def read_camchain(path: PathLike, camera: str = "cam0", *, dtype: torch.dtype = torch.float64) -> CameraModel:
    """Read the camera model of one entry of a Kalibr camchain.

    The whole entry is checked as by :func:`read_camchain_entry`, which also returns the entry's
    ``T_cam_imu``, ``timeshift_cam_imu``, ``line_delay`` and raw mapping.

    Args:
        path: the camchain, plain or gzip-compressed.
        camera: the entry to read.
        dtype: floating-point dtype of the intrinsics and coefficients.

    Returns:
        The camera, intrinsics ``(4,)``.

    Raises:
        InputFileError: as :func:`read_camchain_entry`.
        CameraFileError: as :func:`read_camchain_entry`.
    """
    return read_camchain_entry(path, camera, dtype=dtype).camera


def read_imu_yaml(path: PathLike, imu: str = "imu0") -> ImuNoise:
    """Read a Kalibr ``imu.yaml``: the IMU's noise densities and update rate.

    Args:
        path: the file, plain or gzip-compressed; the keys at the top level or under ``imu`` (Kalibr's
            ``imu0:`` layout); other keys (``rostopic``, ...) are ignored.
        imu: the entry to read when the keys are not at the top level.

    Returns:
        The noise configuration.

    Raises:
        InputFileError: as :func:`read_yaml`.
        ImuConfigFileError: (an :class:`InputFileError` and a :class:`~torchspline.ImuConfigError`) a
            missing key, or a value that is not a finite number, negative, or a zero update rate; with the
            line of the offending key.

    Example:
        >>> import pathlib, tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = pathlib.Path(folder) / "imu.yaml"
        ...     _ = path.write_text("imu0:\\n  accelerometer_noise_density: 2.0e-3\\n  accelerometer_random_walk: 3.0e-3\\n"
        ...                         "  gyroscope_noise_density: 1.6968e-04\\n  gyroscope_random_walk: 1.9393e-05\\n"
        ...                         "  update_rate: 200.0\\n  rostopic: /imu0\\n")
        ...     read_imu_yaml(path).update_rate
        200.0
    """
    document = _load(path)
    config: dict[str, Any] = document.data
    prefix: tuple[str, ...] = ()
    nested = document.data.get(imu)
    if not any(key in config for key in _NOISE_KEYS) and isinstance(nested, dict):
        config, prefix = nested, (imu,)
    try:
        return ImuNoise.from_kalibr(config)
    except ImuConfigError as error:
        key = _leading_key(str(error), config)
        line = document.line(*prefix, key) if key is not None else (document.line(*prefix) if prefix else None)
        where = f"{imu}: " if prefix else ""
        raise ImuConfigFileError(document.name, f"{where}{error}", line) from None
