"""Writing result files atomically: a reader never sees half a file, and a failure leaves the old one.

Every writer renders its whole text first, writes it to a temporary file in the destination's folder
(so that the rename stays on one file system), flushes it to disk and renames it over the destination
with :func:`os.replace`, which is atomic on POSIX and Windows. On any failure the temporary file is
removed and an existing output is left as it was.
"""

from __future__ import annotations

import contextlib
import datetime
import math
import numbers
import os
import tempfile
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import yaml

from ._text import PathLike, display_name
from .errors import OutputFileError

__all__ = ["write_yaml_atomic", "write_text_atomic", "to_plain"]


def _plain(value: Any, where: str, name: str) -> Any:
    if value is None or isinstance(value, (bool, str, bytes, datetime.date)):
        return value  # dates and bytes as an input YAML's timestamps and !!binary gave them: YAML writes them back
    if isinstance(value, (set, frozenset)):  # an input's !!set, written back as one
        return {_plain(item, f"{where}[{item!r}]", name) for item in value}
    if isinstance(value, (torch.Tensor, np.ndarray)):
        array = value.detach().cpu() if isinstance(value, torch.Tensor) else value
        return _plain(array.tolist(), where, name)
    if isinstance(value, np.generic):
        return _plain(value.item(), where, name)
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        number = float(value)
        if not math.isfinite(number):
            raise OutputFileError(name, f"{where or 'the value'} is {number}; only finite numbers are written")
        return number
    if isinstance(value, Mapping):
        plain = {}
        for key, item in value.items():
            if not isinstance(key, (str, int)) or isinstance(key, bool):
                raise OutputFileError(
                    name, f"{where or 'the mapping'} has a key of type {type(key).__name__}; keys must be strings or ints"
                )
            plain[key] = _plain(item, f"{where}.{key}" if where else str(key), name)
        return plain
    if isinstance(value, (list, tuple)):
        return [_plain(item, f"{where}[{i}]", name) for i, item in enumerate(value)]
    raise OutputFileError(
        name,
        f"{where or 'the value'} is a {type(value).__name__}; YAML output holds numbers, strings, booleans, "
        "None, dates, bytes, lists, tuples, sets, mappings, numpy arrays and tensors",
    )


def to_plain(value: Any, path: PathLike = "<yaml>") -> Any:
    """``value`` as plain Python: ints, finite floats, bools, strings, None, lists and dicts (and the
    dates, bytes and sets an input YAML may have held).

    Tensors and numpy arrays become (nested) lists, so a ``(4, 4)`` matrix becomes four rows of four
    floats; tuples become lists; numpy scalars become ints and floats.

    Args:
        value: what to convert.
        path: the file it is meant for, named in errors.

    Raises:
        OutputFileError: a non-finite number, or a value of another type, named by its place in ``value``.

    Example:
        >>> to_plain({"T": torch.eye(2, dtype=torch.float64), "rate": np.float32(200.0), "size": (752, 480)})
        {'T': [[1.0, 0.0], [0.0, 1.0]], 'rate': 200.0, 'size': [752, 480]}
    """
    return _plain(value, "", display_name(path))


def _file_mode(path: PathLike) -> int:
    """The permissions the output gets: the existing file's, or those a plain ``open`` would give."""
    try:
        return os.stat(path).st_mode & 0o7777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def write_text_atomic(path: PathLike, text: str) -> None:
    """Write ``text`` (UTF-8, ``\\n`` line ends) to ``path`` through a temporary file and :func:`os.replace`.

    Args:
        path: the destination; its folder must exist.
        text: the whole content.

    Raises:
        OutputFileError: the folder is missing or not writable, or the destination is a folder; the
            destination is then left as it was.
    """
    name = display_name(path)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        descriptor, temporary = tempfile.mkstemp(prefix=f".{os.path.basename(name)}.", suffix=".tmp", dir=folder)
    except OSError as error:
        raise OutputFileError(name, f"cannot create a file in {folder}: {error.strerror or error}") from None
    try:
        with os.fdopen(descriptor, "w", encoding="utf-8", newline="\n") as file:
            file.write(text)
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temporary, _file_mode(path))
        os.replace(temporary, path)
    except BaseException as error:
        with contextlib.suppress(OSError):
            os.unlink(temporary)
        if isinstance(error, OSError):
            raise OutputFileError(name, f"cannot be written: {error.strerror or error}") from None
        raise


def write_yaml_atomic(path: PathLike, data: Mapping[str, Any]) -> None:
    """Write a mapping as YAML, atomically (see the module docstring).

    Values are converted by :func:`to_plain` before anything is written; innermost lists are written in
    flow style, so a 4x4 matrix reads as four ``[a, b, c, d]`` rows, as in Kalibr's files, and keys keep
    their order. Floats are written with the shortest representation that reads back to the same float64.

    Args:
        path: the destination; its folder must exist.
        data: the content, e.g. a camchain ``{"cam0": {...}}``.

    Raises:
        OutputFileError: a value :func:`to_plain` rejects, ``data`` not a mapping, or an OS error; an
            existing file at ``path`` is left as it was.

    Example:
        >>> import pathlib, tempfile
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = pathlib.Path(folder) / "result.yaml"
        ...     write_yaml_atomic(path, {"T_cam_imu": torch.eye(4, dtype=torch.float64), "timeshift_cam_imu": 0.0})
        ...     print(path.read_text(), end="")
        T_cam_imu:
        - [1.0, 0.0, 0.0, 0.0]
        - [0.0, 1.0, 0.0, 0.0]
        - [0.0, 0.0, 1.0, 0.0]
        - [0.0, 0.0, 0.0, 1.0]
        timeshift_cam_imu: 0.0
    """
    name = display_name(path)
    if not isinstance(data, Mapping):
        raise OutputFileError(name, f"YAML output must be a mapping, got {type(data).__name__}")
    text = yaml.safe_dump(to_plain(data, path), sort_keys=False, default_flow_style=None, allow_unicode=True, width=4096)
    write_text_atomic(path, text)
