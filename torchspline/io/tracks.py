"""Feature-track CSV files: 2D observations of unknown landmarks, and the record they become.

The file is comma-separated, ``timestamp [ns], track_id, u, v [px]``, one row per observation of a tracked
feature in the frame stamped ``timestamp`` (the camera clock's time of row 0); lines whose first non-blank
character is ``#`` (the header ``#timestamp [ns],track_id,u,v``) and blank lines are skipped, and the file
may be gzip-compressed. Rows may come in any order (by frame, as a tracker writes them, or by track).

:func:`read_tracks_csv` keeps the rows with their int64 nanoseconds, as the other readers do;
:meth:`TrackRows.to_feature_tracks` makes the :class:`~torchspline.records.FeatureTracks` record the
inverse-depth residual consumes, each track's reference observation being its first (earliest). A track
with a single observation constrains nothing (its landmark's depth is free) and is dropped there;
:meth:`TrackRows.single_observation_ids` says which.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from ..records import FeatureTracks
from ._text import Column, PathLike, Table, display_name, parse_table, read_text, split_rows
from .errors import InputFileError
from .measurements import relative_seconds

__all__ = ["TrackRows", "read_tracks_csv", "read_tracks"]

TRACK_COLUMNS: tuple[Column, ...] = (
    ("timestamp", "int"),
    ("track_id", "int"),
    ("u", "float"),
    ("v", "float"),
)


class TrackRows(NamedTuple):
    """The observations of a feature-track CSV file, sorted by track id, then time.

    Attributes:
        t_ns: frame timestamps, int64 nanoseconds, ``(R,)``.
        track_id: each observation's track, int64 ``(R,)``, non-negative.
        pixels: measured ``(u, v)``, pixels, float64 ``(R, 2)``.
        line: each observation's 1-based line in the file, int64 ``(R,)``.
    """

    t_ns: torch.Tensor
    track_id: torch.Tensor
    pixels: torch.Tensor
    line: torch.Tensor

    def _counts(self) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.unique_consecutive(self.track_id, return_counts=True)

    def track_ids(self) -> torch.Tensor:
        """The ids of the tracks with at least two observations, ascending, int64 ``(L,)``: landmark ``l``
        of :meth:`to_feature_tracks` is track ``track_ids()[l]``."""
        ids, counts = self._counts()
        return ids[counts >= 2]

    def single_observation_ids(self) -> torch.Tensor:
        """The ids of the tracks with one observation, which :meth:`to_feature_tracks` drops, int64 ``(D,)``."""
        ids, counts = self._counts()
        return ids[counts == 1]

    def to_feature_tracks(self, start_ns: int | torch.Tensor) -> FeatureTracks:
        """The tracks as a :class:`~torchspline.records.FeatureTracks` record, times relative to ``start_ns``.

        Tracks with one observation are dropped. Landmark ``l`` is the ``l``-th remaining track by id (see
        :meth:`track_ids`); its reference is its first observation, which does not appear again among the
        record's observations. Observations are ordered by time, then landmark.

        Args:
            start_ns: the common start of all sensors, int64 nanoseconds (the camera clock's: the camera-IMU
                time shift is the rig's to apply).

        Returns:
            The record: ``t_cam_s`` ``(O,)``, ``pixels`` ``(O, 2)``, ``landmark`` ``(O,)``,
            ``reference_t_cam_s`` ``(L,)``, ``reference_pixels`` ``(L, 2)``, no mask.
        """
        _, inverse, counts = torch.unique_consecutive(self.track_id, return_inverse=True, return_counts=True)
        kept = counts[inverse] >= 2
        first = torch.ones_like(kept)
        first[1:] = self.track_id[1:] != self.track_id[:-1]
        landmark = torch.cumsum((first & kept).to(torch.int64), 0) - 1
        reference, rest = first & kept, ~first & kept
        t_ns, rest_landmark = self.t_ns[rest], landmark[rest]
        order = torch.from_numpy(np.lexsort((rest_landmark.numpy(), t_ns.numpy())))
        return FeatureTracks(
            t_cam_s=relative_seconds(t_ns[order], start_ns),
            pixels=self.pixels[rest][order],
            landmark=rest_landmark[order],
            reference_t_cam_s=relative_seconds(self.t_ns[reference], start_ns),
            reference_pixels=self.pixels[reference],
        )


def read_tracks_csv(path: PathLike) -> TrackRows:
    """Read a feature-track CSV file.

    Args:
        path: the file, plain or gzip-compressed: ``timestamp [ns], track_id, u, v`` per row, in any order.

    Returns:
        The rows sorted by track id, then time (see :class:`TrackRows`).

    Raises:
        InputFileError: a missing, empty, binary or corrupt file; a row without exactly 4 numeric columns, a
            non-integer timestamp or track id, a negative track id, a non-numeric or non-finite pixel, or a
            (timestamp, track_id) pair on two rows (naming both lines); each with the file and line.

    Example:
        >>> import pathlib, tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = pathlib.Path(folder) / "tracks.csv"
        ...     _ = path.write_text("#timestamp [ns],track_id,u,v\\n50000000,7,100.0,200.0\\n50000000,3,30.0,40.0\\n"
        ...                         "100000000,7,101.5,202.0\\n")
        ...     rows = read_tracks_csv(path)
        >>> rows.track_id, rows.line
        (tensor([3, 7, 7]), tensor([3, 2, 4]))
        >>> rows.track_ids(), rows.single_observation_ids()
        (tensor([7]), tensor([3]))
        >>> tracks = rows.to_feature_tracks(start_ns=50000000)
        >>> tracks.reference_pixels, tracks.t_cam_s
        (tensor([[100., 200.]], dtype=torch.float64), tensor([0.0500], dtype=torch.float64))
        >>> tracks.pixels, tracks.landmark
        (tensor([[101.5000, 202.0000]], dtype=torch.float64), tensor([0]))
    """
    name = display_name(path)
    table = parse_table(split_rows(read_text(path), name), TRACK_COLUMNS, delimiter=",")
    negative = np.flatnonzero(table["track_id"] < 0)
    if negative.size:
        row = int(negative[0])
        raise table.error(row, f"column 2 (track_id) must be non-negative, got {table['track_id'][row]}")
    order = np.lexsort((np.arange(len(table)), table["timestamp"], table["track_id"]))
    _check_unique(table, order)
    return TrackRows(
        t_ns=torch.from_numpy(table["timestamp"][order]),
        track_id=torch.from_numpy(table["track_id"][order]),
        pixels=torch.from_numpy(np.stack([table["u"], table["v"]], axis=-1)[order]),
        line=torch.from_numpy(np.asarray(table.rows.lines, dtype=np.int64)[order]),
    )


def _check_unique(table: Table, order: np.ndarray) -> None:
    """Raise on the later row of the earliest-repeated (timestamp, track_id) pair."""
    keys = np.stack([table["track_id"], table["timestamp"]], axis=-1)[order]
    repeated = np.flatnonzero((keys[1:] == keys[:-1]).all(axis=-1))
    if repeated.size:
        # Ties sort by row, so each repeat follows its previous occurrence; report the earliest repeat.
        seconds = order[repeated + 1]
        pick = int(np.argmin(seconds))
        second, first = int(seconds[pick]), int(order[repeated[pick]])
        raise table.error(
            second,
            f"track_id {table['track_id'][second]} is observed twice in the frame at {table['timestamp'][second]} ns "
            f"(first on line {table.rows.lines[first]}); expected one observation per track and frame",
        )


def read_repeated_tracks_csv(path: PathLike) -> TrackRows:
    """:func:`read_tracks_csv`, refusing a file in which no track is observed twice (nothing to fuse).

    Raises:
        InputFileError: as :func:`read_tracks_csv`, or no track with two observations.
    """
    rows = read_tracks_csv(path)
    if rows.track_ids().numel() == 0:
        raise InputFileError(
            display_name(path),
            f"expected a track observed in at least 2 frames, got {rows.track_id.numel()} observations, each of its own track",
        )
    return rows


def read_tracks(path: PathLike, t0_ns: int | None = None) -> FeatureTracks:
    """Read a feature-track CSV file into a :class:`~torchspline.records.FeatureTracks` record.

    The shorthand of ``read_tracks_csv(path).to_feature_tracks(t0_ns)``: tracks with one observation are
    dropped, and landmark ``l`` is the ``l``-th remaining track by id (use :func:`read_tracks_csv` for the
    ids).

    Args:
        path: the file (see :func:`read_tracks_csv`).
        t0_ns: the time base, int64 nanoseconds; None for the file's earliest timestamp.

    Returns:
        The record, times in float64 seconds since ``t0_ns``.

    Raises:
        InputFileError: as :func:`read_tracks_csv`, or a file with no track observed at least twice.

    Example:
        >>> import pathlib, tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = pathlib.Path(folder) / "tracks.csv"
        ...     _ = path.write_text("#timestamp [ns],track_id,u,v\\n1000000000,0,10.0,20.0\\n1050000000,0,11.0,21.0\\n")
        ...     tracks = read_tracks(path)
        >>> tracks.reference_t_cam_s, tracks.t_cam_s, tracks.landmark
        (tensor([0.], dtype=torch.float64), tensor([0.0500], dtype=torch.float64), tensor([0]))
    """
    rows = read_repeated_tracks_csv(path)
    start = int(rows.t_ns.min()) if t0_ns is None else t0_ns
    return rows.to_feature_tracks(start)
