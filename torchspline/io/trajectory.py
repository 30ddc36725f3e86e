"""Trajectory files: EuRoC ground truth and TUM, read into poses ``T_world_body``; TUM written.

* EuRoC (``state_groundtruth_estimate0/data.csv``): comma-separated, ``timestamp [ns], p_x, p_y, p_z,
  q_w, q_x, q_y, q_z`` and further columns (velocity, biases: 17 in all), which are ignored.
* TUM: whitespace-separated ``t [s] tx ty tz qx qy qz qw``.

Both quaternions are Hamilton, rotating body-frame vectors into the world frame, but in different
orders: EuRoC writes ``w, x, y, z`` (scalar first), TUM ``x, y, z, w`` (scalar last). They are converted
with pytorch-kinematics' ``quaternion_to_matrix`` and ``matrix_to_quaternion`` (both ``w, x, y, z``).
TUM seconds are converted to integer nanoseconds from their decimal text, exactly, so nothing is lost
to float64 (whose spacing at 1.4e9 s is 0.24 µs).
"""

from __future__ import annotations

import re
from typing import Literal, NamedTuple

import numpy as np
import torch

from .._pytorch_kinematics import rotation_conversions
from .._validation import check_shape
from ..errors import ShapeError
from ._text import Column, PathLike, Rows, decimal_seconds_to_ns, display_name, parse_table, read_text, split_rows
from .errors import OutputFileError
from .output import write_text_atomic

__all__ = ["Poses", "read_poses", "write_tum"]

EUROC_COLUMNS: tuple[Column, ...] = (
    ("timestamp", "int"),
    ("p_x", "float"),
    ("p_y", "float"),
    ("p_z", "float"),
    ("q_w", "float"),
    ("q_x", "float"),
    ("q_y", "float"),
    ("q_z", "float"),
)
TUM_COLUMNS: tuple[Column, ...] = (
    ("t", "decimal"),
    ("tx", "float"),
    ("ty", "float"),
    ("tz", "float"),
    ("qx", "float"),
    ("qy", "float"),
    ("qz", "float"),
    ("qw", "float"),
)
# A quaternion further than this from unit norm is taken for a wrong column, not rounding.
_QUATERNION_NORM_TOLERANCE = 1e-3
_NS_PER_S = 1_000_000_000
_INT64 = np.iinfo(np.int64)


class Poses(NamedTuple):
    """The poses of a trajectory file, in file order.

    Attributes:
        t_ns: timestamps, int64 nanoseconds, strictly increasing, ``(M,)``.
        T_world_body: the body's poses in the world frame, float64 ``(M, 4, 4)``.
        format: ``"euroc"`` or ``"tum"``, as told from the file's content.
    """

    t_ns: torch.Tensor
    T_world_body: torch.Tensor
    format: Literal["euroc", "tum"]


def _detect(rows: Rows) -> Literal["euroc", "tum"]:
    first = rows.text[0]
    commas = first.split(",")
    if len(commas) > 1:
        if len(commas) >= 8 and re.fullmatch(r"\s*[0-9]+\s*", commas[0]):
            return "euroc"
        got = f"{len(commas)} comma-separated columns starting with {commas[0].strip()!r}"
    else:
        fields = first.split()
        if len(fields) == 8:
            return "tum"
        got = f"{len(fields)} whitespace-separated columns"
    raise rows.error(
        0,
        "expected a EuRoC ground-truth row (comma-separated, at least 8 columns: timestamp [ns] as an integer, "
        f"p_x, p_y, p_z, q_w, q_x, q_y, q_z) or a TUM row (8 whitespace-separated columns: t [s], tx, ty, tz, "
        f"qx, qy, qz, qw), got {got}",
    )


def read_poses(path: PathLike) -> Poses:
    """Read a EuRoC ground-truth CSV or a TUM trajectory, telling them apart by their content.

    The first data row decides: comma-separated with at least 8 columns and an integer first column
    (nanoseconds) is EuRoC; 8 whitespace-separated columns is TUM. Quaternions within 1e-3 of unit norm
    are normalised.

    Args:
        path: the file, plain or gzip-compressed; lines starting with ``#`` are skipped.

    Returns:
        ``(t_ns, T_world_body, format)``: int64 ``(M,)``, float64 ``(M, 4, 4)``, ``"euroc"`` or ``"tum"``.

    Raises:
        InputFileError: a missing, empty, binary or corrupt file; a first row of neither format; a row with
            too few columns (or, for TUM, too many), a non-numeric or non-finite value, a quaternion far
            from unit norm, or timestamps that do not strictly increase; each with the file and line.

    Example:
        >>> import pathlib, tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = pathlib.Path(folder) / "groundtruth.txt"
        ...     _ = path.write_text("# t[s] tx ty tz qx qy qz qw\\n1403715274.30214 1.0 2.0 3.0 0.0 0.0 0.7071068 0.7071068\\n")
        ...     poses = read_poses(path)
        >>> poses.format, poses.t_ns
        ('tum', tensor([1403715274302140000]))
        >>> poses.T_world_body[0].round(decimals=6)
        tensor([[ 0., -1.,  0.,  1.],
                [ 1.,  0.,  0.,  2.],
                [ 0.,  0.,  1.,  3.],
                [ 0.,  0.,  0.,  1.]], dtype=torch.float64)
    """
    name = display_name(path)
    rows = split_rows(read_text(path), name)
    kind = _detect(rows)
    if kind == "euroc":
        table = parse_table(rows, EUROC_COLUMNS, delimiter=",", extra_columns=True)
        t_ns = table["timestamp"]
        position = np.stack([table["p_x"], table["p_y"], table["p_z"]], axis=-1)
        quaternion_wxyz = np.stack([table["q_w"], table["q_x"], table["q_y"], table["q_z"]], axis=-1)
    else:
        table = parse_table(rows, TUM_COLUMNS, delimiter=None)
        stamps = np.empty(len(table), dtype=np.int64)
        for row, text in enumerate(table["t"]):
            try:
                stamps[row] = decimal_seconds_to_ns(text)
            except ValueError:
                raise table.error(
                    row, f"column 1 (t) must be a finite decimal number of seconds within int64 nanoseconds, got {str(text)!r}"
                ) from None
        table.values["t"] = t_ns = stamps
        position = np.stack([table["tx"], table["ty"], table["tz"]], axis=-1)
        quaternion_wxyz = np.stack([table["qw"], table["qx"], table["qy"], table["qz"]], axis=-1)
    table.check_increasing(table.columns[0], strict=True)
    norm = np.linalg.norm(quaternion_wxyz, axis=-1)
    bad = np.flatnonzero(~(np.abs(norm - 1.0) <= _QUATERNION_NORM_TOLERANCE))
    if bad.size:
        row = int(bad[0])
        order = "q_w, q_x, q_y, q_z" if kind == "euroc" else "qx, qy, qz, qw"
        raise table.error(
            row, f"the quaternion ({order}) must have unit norm (within {_QUATERNION_NORM_TOLERANCE:g}), got norm {norm[row]:.6g}"
        )
    quaternion = torch.from_numpy(quaternion_wxyz / norm[:, None])
    T_world_body = torch.eye(4, dtype=torch.float64).repeat(len(table), 1, 1)
    T_world_body[:, :3, :3] = rotation_conversions().quaternion_to_matrix(quaternion)
    T_world_body[:, :3, 3] = torch.from_numpy(position)
    return Poses(torch.from_numpy(np.ascontiguousarray(t_ns)), T_world_body, kind)


def _seconds_text(ns: int) -> str:
    """Exact decimal seconds of integer nanoseconds, 9 decimals."""
    sign = "-" if ns < 0 else ""
    whole, fraction = divmod(abs(ns), _NS_PER_S)
    return f"{sign}{whole}.{fraction:09d}"


def write_tum(path: PathLike, t_s: torch.Tensor, T_world_body: torch.Tensor, *, start_ns: int = 0) -> None:
    """Write poses as a TUM trajectory (``t tx ty tz qx qy qz qw``), atomically.

    Times are written as ``start_ns + round(t_s * 1e9)`` nanoseconds, in seconds with 9 decimals, so
    :func:`read_poses` gets those nanoseconds back exactly; pass the ``start_ns`` the times were taken
    relative to. Quaternions have ``qw >= 0``; numbers are written with the shortest text that reads back
    to the same float64. A ``#`` header line names the columns.

    Args:
        path: the destination; its folder must exist.
        t_s: float64 seconds since ``start_ns``, ``(M,)``.
        T_world_body: the poses, ``(M, 4, 4)``; the rotation block is taken to be a rotation.
        start_ns: the start the times are relative to, nanoseconds.

    Raises:
        ShapeError: wrong shapes, ``t_s`` not float64, or ``start_ns`` not an integer.
        OutputFileError: non-finite times or poses, or nanoseconds outside int64; or an OS error, the
            destination then left as it was.

    Example:
        >>> import pathlib, tempfile
        >>> T_world_body = torch.eye(4, dtype=torch.float64).expand(2, 4, 4).clone()
        >>> T_world_body[1, :3, 3] = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = pathlib.Path(folder) / "trajectory.txt"
        ...     write_tum(path, torch.tensor([0.0, 0.005], dtype=torch.float64), T_world_body, start_ns=1403715274302140000)
        ...     print(path.read_text(), end="")
        # t[s] tx ty tz qx qy qz qw
        1403715274.302140000 0.0 0.0 0.0 0.0 0.0 0.0 1.0
        1403715274.307140000 1.0 2.0 3.0 0.0 0.0 0.0 1.0
    """
    name = display_name(path)
    sizes = check_shape(T_world_body, "T_world_body", ("M", 4, 4))
    check_shape(t_s, "t_s", (sizes["M"],))
    if t_s.dtype != torch.float64:
        raise ShapeError(f"t_s must be float64 seconds, got dtype {t_s.dtype}")
    if isinstance(start_ns, bool) or not isinstance(start_ns, (int, np.integer)):
        raise ShapeError(f"start_ns must be an integer number of nanoseconds, got {start_ns!r}")
    t_s = t_s.detach().cpu()
    poses = T_world_body.detach().cpu().to(torch.float64)
    bad_times = torch.nonzero(~torch.isfinite(t_s)).flatten()
    if bad_times.numel():
        index = int(bad_times[0])
        raise OutputFileError(name, f"t_s must be finite, got {t_s[index].item()} at index {index}")
    bad_poses = torch.nonzero(~torch.isfinite(poses).flatten(1).all(-1)).flatten()
    if bad_poses.numel():
        raise OutputFileError(name, f"T_world_body must be finite, got a non-finite pose at index {int(bad_poses[0])}")
    relative_ns = np.rint(t_s.numpy() * 1e9)
    if relative_ns.size and np.abs(relative_ns).max() >= 2.0**63:
        raise OutputFileError(name, "t_s * 1e9 must fit in int64 nanoseconds")
    stamps_ns = [int(start_ns) + ns for ns in relative_ns.astype(np.int64).tolist()]
    if stamps_ns and not (_INT64.min <= min(stamps_ns) and max(stamps_ns) <= _INT64.max):
        raise OutputFileError(name, f"start_ns + t_s * 1e9 must fit in int64 nanoseconds, got up to {max(stamps_ns, key=abs)}")
    quaternion = rotation_conversions().matrix_to_quaternion(poses[:, :3, :3])
    quaternion = torch.where(quaternion[:, :1] < 0, -quaternion, quaternion)
    # TUM order x, y, z, w; and +0.0 for -0.0, which a flipped zero component would otherwise print.
    values = torch.cat([poses[:, :3, 3], quaternion[:, 1:], quaternion[:, :1]], dim=-1) + 0.0
    lines = ["# t[s] tx ty tz qx qy qz qw"]
    for ns, row in zip(stamps_ns, values.tolist()):
        lines.append(" ".join([_seconds_text(ns), *map(repr, row)]))
    write_text_atomic(path, "\n".join(lines) + "\n")
