"""C loops for the hot paths: the closed-form spline Jacobians, SE(3) spline evaluation, the solvers'
Gauss-Newton sums and block-banded solves, and the truth-free initialisation's preintegration
(``_native_window.c``: its lookups, rotation products, Hermite and SO(3) exponentials, which each
window's Gauss-Newton steps repeat).

:func:`torchspline._local_jacobians.se3_local_jacobians` runs eagerly as some 80 batched 6 x 6
matrix products and 130 concatenations per call over all queries, so its time goes to memory traffic
and per-matrix overhead rather than arithmetic (8,192 queries with two derivatives: about 150 ms on
the 2-core CI VM). The same recurrences written per query in C (``_native_kernels.c``, which also
gathers each query's control data) keep a query's matrices in L1 cache: 5-10x faster; SE(3)
evaluation (:func:`torchspline._kernels.evaluate_lie`) the same way, 1.6-3x
(``benchmarks/native_kernels.py``). The solvers' sums over residual rows (:func:`normal_equations`,
``_native_normal.c``) and their banded Cholesky solves (:func:`banded_solve`, ``_native_banded.c``)
replace per-bin and per-group torch calls the same way; the sums can compute the spline's local
Jacobians row by row themselves (:class:`DeferredJacobians`), so that the solvers never store them, and
a row of its own query its Jacobian by reverse accumulation, without them.
The sources are compiled by the system's C compiler on first use (about 2 s) and cached. Nothing
requires them: without a C compiler, with ``TORCHSPLINE_NATIVE=0``, for float32, on a GPU, under
``compiled_kernels()`` (the spline loops) or when an input carries a graph or a tangent, the torch
code runs, and tests/test_native.py and tests/test_native_solvers.py hold the two to the same numbers.

The loops run on ``torch.get_num_threads()`` OpenMP threads, so they share torch's own behaviour
after ``fork``: a forked child that keeps the parent's threads hangs in torch's kernels and in
these alike (measured on the CI VM), and works after ``torch.set_num_threads(1)``, as DataLoader
workers set it.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import NamedTuple

import torch

from ._kernels import Outputs, _components
from ._validation import broadcast_shapes
from .basis import Rows

__all__ = [
    "ChainedJacobian",
    "DeferredJacobians",
    "available",
    "banded_solve",
    "hermite",
    "imu_linearised",
    "lagrange4",
    "normal_equations",
    "pose_residuals",
    "prefix_products3",
    "se3_control",
    "se3_evaluate",
    "se3_local_jacobians",
    "se3_relative",
    "se3_relative_linearisation",
    "so3_exp",
]

_SOURCE_NAMES = ("_native_kernels.c", "_native_banded.c", "_native_normal.c", "_native_imu.c", "_native_control.c", "_native_window.c")
_SOURCES = [Path(__file__).with_name(name) for name in _SOURCE_NAMES]
_HEADERS = [Path(__file__).with_name("_native_common.h")]  # included by the sources: part of the cache key
# -march=native: 8,192 queries with two derivatives in 19 against 27 ms with the baseline instruction
# set (the same VM, the same hour); the cache key holds the CPU's flags, so that a cache shared by
# different machines never loads code built for another CPU. Without OpenMP (Apple's clang) the loop
# runs on one thread.
_FLAGS = [["-O3", "-march=native", "-fopenmp"], ["-O3", "-march=native"], ["-O3"]]
# -ffp-contract=fast: ISO C (-std=c99) turns off fusing a * b + c into one instruction, which the loops
# are mostly made of; fused, the Gauss-Newton sums with the spline's Jacobians of 8 x 2,000 IMU samples
# took 57.1 against 63.7 ms on one thread (the 2-core CI VM, alternating, medians of 15), the results
# within 1e-15 relative.
_COMMON = ["-shared", "-fPIC", "-std=c99", "-ffp-contract=fast"]
_MAX_ORDER = 8  # MAX_ORDER in the C source
_library: ctypes.CDLL | None | bool = False  # False: not tried yet; None: unavailable


def _cache_dir() -> Path:
    """``TORCHSPLINE_CACHE``, else ``~/.cache/torchspline`` (a RuntimeError without a home directory),
    absolute: dlopen looks a name without a slash (``TORCHSPLINE_CACHE=.``) up on the loader's search
    path, not in the current directory, so the library was never found and was built in every process."""
    configured = os.environ.get("TORCHSPLINE_CACHE")
    return Path(configured).absolute() if configured else Path.home() / ".cache" / "torchspline"


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _marker(target: Path) -> Path:
    return target.with_name(target.name + ".sha256")


def _intact(target: Path) -> bool:
    """Whether ``target`` is the library a build finished: its marker (written after the rename, with
    the built file's hash) matches it. Loading a truncated library (a crash after the rename, an
    interrupted cache copy) kills the process with SIGBUS, which no check after loading can catch."""
    try:
        return _marker(target).read_text().strip() == _digest(target)
    except OSError:
        return False


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((line for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        return platform.processor()


def _compiler() -> list[str] | None:
    """The C compiler's command words: ``CC`` split as a shell would (``ccache gcc``, ``gcc -m64``), else
    ``cc``; None where it is not installed (with a warning where ``CC`` named it: without one the eager
    code runs 5-10x slower on the local Jacobians, and nothing else says why)."""
    configured = os.environ.get("CC", "").strip()
    try:
        words = shlex.split(configured) if configured else ["cc"]
    except ValueError:  # unbalanced quotes
        words = []
    found = shutil.which(words[0]) if words else None
    if found is None:
        if configured:
            warnings.warn(f"torchspline: CC={configured!r} names no compiler found here; the native spline loops are off", stacklevel=4)
        return None
    return [found, *words[1:]]


def _compile(compiler: list[str], target: Path) -> None:
    """Build the library at ``target`` with the first set of flags that compiles."""
    target.parent.mkdir(parents=True, exist_ok=True)
    errors = []
    # Built under a temporary name and renamed: processes that build at once (torchrun) never load a
    # half-written file.
    with tempfile.TemporaryDirectory(dir=target.parent) as scratch:
        built = Path(scratch) / target.name
        for flags in _FLAGS:
            command = [*compiler, *flags, *_COMMON, *map(str, _SOURCES), "-o", str(built), "-lm"]
            done = subprocess.run(command, capture_output=True, timeout=120)
            if done.returncode == 0:
                with open(built, "rb") as f:
                    os.fsync(f.fileno())  # on disk before the rename makes it visible
                digest = _digest(built)
                os.replace(built, target)
                marker = Path(scratch) / "marker"
                marker.write_text(digest)
                os.replace(marker, _marker(target))
                return
            errors.append(done.stderr.decode(errors="replace")[-300:])
    raise OSError(" / ".join(errors))


def _build() -> ctypes.CDLL | None:
    """The compiled library, built into the cache directory when absent; None without a C compiler or
    when the build fails (with a warning)."""
    compiler = _compiler()
    if compiler is None:
        return None
    try:
        sources = [source.read_bytes() for source in (*_SOURCES, *_HEADERS)]
        key = hashlib.sha1(b"\n".join([*sources, repr((compiler, _FLAGS, _COMMON, platform.machine(), _cpu_flags())).encode()]))
        target = _cache_dir() / f"kernels-{key.hexdigest()[:16]}.so"
        if not _intact(target):
            _compile(compiler, target)
        try:
            return _declared(ctypes.CDLL(str(target)))
        except (OSError, AttributeError):  # not the library it should be (symbols missing): built once more
            _compile(compiler, target)
            return _declared(ctypes.CDLL(str(target)))
    except (OSError, AttributeError, RuntimeError, subprocess.SubprocessError) as error:
        warnings.warn(f"torchspline: the native spline loops could not be built ({error}); using the eager code", stacklevel=3)
        return None


def _declared(library: ctypes.CDLL) -> ctypes.CDLL:
    """``library`` with its functions' argument and result types set (AttributeError: one missing)."""
    sizes = [ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, ctypes.c_int, ctypes.c_int, ctypes.c_int]  # queries ... threads
    for name, pointers in (("torchspline_se3_local_jacobians", 11), ("torchspline_se3_evaluate", 10)):
        function = getattr(library, name)
        function.restype = ctypes.c_int
        function.argtypes = sizes + [ctypes.c_void_p] * pointers
    library.torchspline_banded_solve.restype = ctypes.c_int
    library.torchspline_banded_solve.argtypes = [ctypes.c_int64, ctypes.c_int64, ctypes.c_int, ctypes.c_int, ctypes.c_int64, ctypes.c_int]
    library.torchspline_banded_solve.argtypes += [ctypes.c_void_p] * 4
    library.torchspline_normal_equations.restype = ctypes.c_int
    sums = [ctypes.c_int64] * 3 + [ctypes.c_int] * 6 + [ctypes.c_int64]
    library.torchspline_normal_equations.argtypes = sums + [ctypes.c_void_p] * 14
    library.torchspline_imu_linearised.restype = ctypes.c_int
    imu = [ctypes.c_int64, ctypes.c_int64, ctypes.c_int, ctypes.c_int] + [ctypes.c_void_p] * 14 + [ctypes.c_double] * 2
    library.torchspline_imu_linearised.argtypes = imu + [ctypes.c_void_p] * 6
    library.torchspline_se3_control.restype = ctypes.c_int
    library.torchspline_se3_control.argtypes = [ctypes.c_int64, ctypes.c_int] + [ctypes.c_void_p] * 4
    library.torchspline_se3_relative.restype = ctypes.c_int
    library.torchspline_se3_relative.argtypes = [ctypes.c_int64, ctypes.c_int64, ctypes.c_int] + [ctypes.c_void_p] * 3
    library.torchspline_se3_relative_linearisation.restype = ctypes.c_int
    library.torchspline_se3_relative_linearisation.argtypes = [ctypes.c_int64, ctypes.c_int64, ctypes.c_int] + [ctypes.c_void_p] * 4
    library.torchspline_pose_residuals.restype = ctypes.c_int
    pose = [ctypes.c_int64, ctypes.c_int] + [ctypes.c_void_p] * 4 + [ctypes.c_double] * 2
    library.torchspline_pose_residuals.argtypes = pose + [ctypes.c_void_p] * 2
    library.torchspline_lagrange4.restype = ctypes.c_int
    library.torchspline_lagrange4.argtypes = [ctypes.c_int64] * 3 + [ctypes.c_void_p] * 4
    library.torchspline_prefix_products3.restype = ctypes.c_int
    library.torchspline_prefix_products3.argtypes = [ctypes.c_int64] + [ctypes.c_void_p] * 2
    library.torchspline_hermite.restype = ctypes.c_int
    library.torchspline_hermite.argtypes = [ctypes.c_int64] * 3 + [ctypes.c_void_p] * 6
    library.torchspline_so3_exp.restype = ctypes.c_int
    library.torchspline_so3_exp.argtypes = [ctypes.c_int64] + [ctypes.c_void_p] * 3
    return library


def available() -> bool:
    """Whether the native loop is built and enabled (``TORCHSPLINE_NATIVE`` unset or not ``0``)."""
    global _library
    if os.environ.get("TORCHSPLINE_NATIVE", "1") == "0":
        return False
    if _library is False:
        _library = _build()
    return _library is not None


def _applies(inputs: list[torch.Tensor], order: int) -> bool:
    """Whether the C loops can take ``inputs``: float64 on the CPU, no graph to keep, no tangents."""
    return (
        order <= _MAX_ORDER
        and all(x.dtype == torch.float64 and x.device.type == "cpu" for x in inputs)
        and not (torch.is_grad_enabled() and any(x.requires_grad for x in inputs))
        and torch._C._functorch.peek_interpreter_stack() is None  # inside torch.func: wrapped tensors
        and torch.autograd.forward_ad._current_level < 0  # a dual level open: inputs may carry tangents
        and available()
    )


class _Queries(NamedTuple):
    """The spline loops' inputs for queries ``(*batch, M)``, contiguous: ``segment`` ``(*batch, M)``,
    ``basis`` ``(D, N - 1, *batch, M)``, the control data broadcast to ``batch``."""

    segment: torch.Tensor
    basis: torch.Tensor
    control: list[torch.Tensor]
    per_batch: int
    knots: int
    order: int
    derivatives: int


def _queries(
    segment: torch.Tensor,
    batch: torch.Size,
    basis: list[list[torch.Tensor]],
    control: list[tuple[torch.Tensor, int]],
    order: int,
    derivatives: int,
) -> _Queries:
    """The inputs of the spline loops for queries ``(*batch, M)`` in segments ``segment`` ``(*Bt, M)``:
    ``basis`` lists of ``(*Bt, M)`` tensors, ``control`` the per-knot data ``(*B, K', *E)`` with the
    number of their trailing dims ``E`` (broadcast to ``batch`` here). The C loops read control data
    unchecked, so the segments are checked here (:func:`torchspline._kernels.locate` clamps them, so
    this never fails on its output)."""
    queries = (*batch, segment.shape[-1])
    knots = control[0][0].shape[-3]
    # The C loops read every control array with rotation_k's knot count: sizes checked, not trusted.
    expected = [(knots, 3, 3), (knots, 3), (knots - 1, 6), (knots - 1, 6, 6), (knots - 1, 6, 6)]
    for (c, tail), shape in zip(control, expected):
        if tuple(c.shape[c.ndim - tail :]) != shape:
            raise ValueError(f"expected control data of {knots} knots, shapes (..., {', '.join(map(str, shape))}), got {tuple(c.shape)}")
    lists = 4 if len(control) == 5 else 3  # the local Jacobians read the third time derivative too
    if len(basis) != lists or any(len(values) != order - 1 for values in basis):
        raise ValueError(f"expected {lists} lists of {order - 1} basis values, got {[len(v) for v in basis]}")
    # The C loops read int64: an int32 segment read so pairs its values into indices past the control data.
    if segment.dtype != torch.int64:
        raise ValueError(f"expected int64 segments, got {segment.dtype}")
    segment = segment.expand(queries).contiguous()
    if segment.numel() and not (int(segment.min()) >= 0 and int(segment.max()) <= knots - order):
        raise ValueError(f"segments must lie in [0, {knots - order}], got [{int(segment.min())}, {int(segment.max())}]")
    stacked = torch.stack([torch.stack([b.expand(queries) for b in values]) for values in basis]).contiguous()
    data = [c.expand(*batch, *c.shape[c.ndim - tail :]).contiguous() for c, tail in control]
    return _Queries(segment, stacked, data, segment.shape[-1], knots, order, derivatives)


def _run(name: str, inputs: _Queries, outputs: list[torch.Tensor | None]) -> None:
    """Call the spline loop ``name`` on ``inputs`` with the empty results ``outputs`` (None: not computed)."""
    if inputs.segment.numel() == 0:  # no queries: nothing to fill (the C loops refuse M = 0)
        return
    sizes = (inputs.segment.numel(), inputs.per_batch, inputs.knots, inputs.order - 1, inputs.derivatives, torch.get_num_threads())
    pointers = [None if x is None else x.data_ptr() for x in (inputs.segment, inputs.basis, *inputs.control, *outputs)]
    status = getattr(_library, name)(*sizes, *pointers)
    if status != 0:
        raise RuntimeError(f"native {name} refused order={inputs.order}, derivatives={inputs.derivatives}")


class _SplineQueries(ctypes.Structure):
    """``SplineQueries`` of ``_native_common.h``."""

    _fields_ = [(name, ctypes.c_int64) for name in ("queries", "per_batch", "knots")]
    _fields_ += [(name, ctypes.c_int) for name in ("steps", "derivatives")]
    _fields_ += [(name, ctypes.c_void_p) for name in ("segment", "basis", "rotation_k", "position_k", "relative_k", "earlier_k", "later_k")]


class DeferredJacobians:
    """The ``d_local`` of :func:`se3_local_jacobians`, ``(*Q, n, 6 N)``, left uncomputed: the C sums
    (:func:`normal_equations`, through a :class:`ChainedJacobian`) compute each row's query's in their
    loop from the spline loop's inputs, so that they are never stored, and a row whose query is its own
    (an IMU sample, a pose, a rolling-shutter corner) gets its Jacobian backwards through the spline's
    recurrences without them (``torchspline_spline_query_rows``); :meth:`materialise` computes them all.

    In a batch of 8 mocap sequences a linearisation's chunk of 8 x 1024 IMU queries has 28 MB of them,
    written by one loop into freshly allocated memory and read back by the next: deferred, the batched
    fit took 5-16 % less time, 2-5x fewer page faults and 50 MB less peak memory (docs/benchmarks.md,
    "Deferred local Jacobians"); one sequence's fit within the noise (-1 to +6 %).
    """

    def __init__(self, inputs: _Queries) -> None:
        # Detached: data for the C loop, which never follows a graph (made under no_grad, read later).
        self.inputs = inputs._replace(basis=inputs.basis.detach(), control=[c.detach() for c in inputs.control])
        self.shape = torch.Size((*inputs.segment.shape, 6 * (1 + inputs.derivatives), 6 * inputs.order))
        self.device = inputs.segment.device

    def materialise(self) -> torch.Tensor:
        """The Jacobians themselves, :attr:`shape`."""
        queries, (n, width) = self.shape[:-2], self.shape[-2:]
        outputs = [_empty(*queries, 3, 3), _empty(*queries, n), _empty(*queries, n, width), _empty(*queries, n)]
        _run("torchspline_se3_local_jacobians", self.inputs, outputs)
        return outputs[2]

    def structure(self) -> _SplineQueries:
        """The inputs as the C structure (valid while this object lives)."""
        x = self.inputs
        pointers = [t.data_ptr() for t in (x.segment, x.basis, *x.control)]
        return _SplineQueries(x.segment.numel(), x.per_batch, x.knots, x.order - 1, x.derivatives, *pointers)


def _empty(*shape: int) -> torch.Tensor:
    return torch.empty(*shape, dtype=torch.float64, device="cpu")


def se3_evaluate(
    x: torch.Tensor, rotation_k: torch.Tensor, position_k: torch.Tensor, relative_k: torch.Tensor, rows: Rows, dt: float, derivatives: int
) -> Outputs | None:
    """:func:`torchspline._kernels.evaluate_lie` of kind ``"se3"`` (same arguments and results) by the
    C loop, or None where it does not apply (as :func:`se3_local_jacobians`)."""
    order = len(rows)
    if not _applies([x, rotation_k, position_k, relative_k], order):
        return None
    batch = broadcast_shapes(rotation_k.shape[:-3], x.shape[:-1])
    queries = (*batch, x.shape[-1])
    segment, lam, dlam, ddlam = _components(x, rows, rotation_k.shape[-3] - order + 1, dt, derivatives, torch.float64)
    zeros = [torch.zeros_like(lam[0])] * (order - 1)
    pose = _empty(*queries, 4, 4)
    angular_velocity, angular_acceleration, velocity, acceleration = (_empty(*queries, 3) for _ in range(4))
    control = [(rotation_k, 3), (position_k, 2), (relative_k, 2)]
    outputs = [pose, angular_velocity, angular_acceleration, velocity, acceleration]
    inputs = _queries(segment, batch, [lam, dlam or zeros, ddlam or zeros], control, order, derivatives)
    _run("torchspline_se3_evaluate", inputs, outputs)
    if derivatives == 0:
        return pose, None, None, None, None
    if derivatives == 1:
        return pose, angular_velocity, None, velocity, None
    return pose, angular_velocity, angular_acceleration, velocity, acceleration


def se3_local_jacobians(
    segment: torch.Tensor,
    basis: list[list[torch.Tensor]],
    rotation_k: torch.Tensor,
    position_k: torch.Tensor,
    linearisation: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    derivatives: int,
    defer: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | DeferredJacobians, torch.Tensor] | None:
    """:func:`torchspline._local_jacobians.se3_local_jacobians` at queries in segments ``segment``
    ``(*Bt, M)`` (int64) of a spline with control rotations ``rotation_k`` ``(*B, K, 3, 3)``, positions
    ``position_k`` ``(*B, K, 3)`` and :meth:`~torchspline.SE3Spline.relative_linearisation`
    ``linearisation``, by the C loop (which also does the gathers); ``basis``: the cumulative basis
    values and their first three time derivatives, four lists of ``N - 1`` tensors ``(*Bt, M)``. The
    same results as the eager function, ``(*broadcast(B, Bt), M, ...)``, or None where the C loop does
    not apply: not :func:`available`, not float64 on the CPU, an order above 8, inputs that require
    grad while grad mode is on, or inside ``torch.func`` transforms and forward-mode levels (whose
    tensors carry tangents a C loop would drop). With ``defer``, ``d_local`` is a
    :class:`DeferredJacobians` for the C sums to compute row by row."""
    relative_k, earlier_k, later_k = linearisation
    order = len(basis[0]) + 1
    if not _applies([rotation_k, position_k, relative_k, earlier_k, later_k, *(b for values in basis for b in values)], order):
        return None
    batch = broadcast_shapes(rotation_k.shape[:-3], segment.shape[:-1])
    queries, n = (*batch, segment.shape[-1]), 6 * (1 + derivatives)
    outputs = [_empty(*queries, 3, 3), _empty(*queries, n), None if defer else _empty(*queries, n, 6 * order), _empty(*queries, n)]
    control = [(rotation_k, 3), (position_k, 2), (relative_k, 2), (earlier_k, 3), (later_k, 3)]
    inputs = _queries(segment, batch, basis, control, order, derivatives)
    _run("torchspline_se3_local_jacobians", inputs, outputs)
    rotation, value, d_local, d_time = outputs
    return rotation, value, DeferredJacobians(inputs) if defer else d_local, d_time


def se3_control(tangent: torch.Tensor, reference: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """:meth:`~torchspline.SE3Spline.apply_increments` (``exp(tangent) reference``) of ``tangent``
    ``(*B, K, 6)`` on ``reference`` ``(*B', K, 4, 4)`` (batch dims broadcast) by the C loop
    (``_native_control.c``): ``(rotation (*B, K, 3, 3), position (*B, K, 3))``, or None where it does
    not apply (as for :func:`se3_local_jacobians`)."""
    if not _applies([tangent, reference], 1):
        return None
    if tangent.shape[-1:] != (6,) or reference.shape[-2:] != (4, 4):  # the C loop reads them unchecked
        raise ValueError(f"expected tangents (..., 6) and poses (..., 4, 4), got {tuple(tangent.shape)} and {tuple(reference.shape)}")
    batch = broadcast_shapes(tangent.shape[:-1], reference.shape[:-2])
    tangent, reference = tangent.expand(*batch, 6).contiguous(), reference.expand(*batch, 4, 4).contiguous()
    rotation, position = _empty(*batch, 3, 3), _empty(*batch, 3)
    status = _library.torchspline_se3_control(
        tangent.numel() // 6, torch.get_num_threads(), tangent.data_ptr(), reference.data_ptr(), rotation.data_ptr(), position.data_ptr()
    )
    if status != 0:
        raise RuntimeError(f"native control poses failed with status {status}")
    return rotation, position


def se3_relative(rotation: torch.Tensor, position: torch.Tensor) -> torch.Tensor | None:
    """:meth:`~torchspline.SE3Spline.relative_tangents` (``log(T_k^-1 T_k+1)`` of neighbours) of control
    rotations ``(*B, K, 3, 3)`` and positions ``(*B, K, 3)`` by the C loop: ``(*B, K - 1, 6)``, or
    None where it does not apply (as for :func:`se3_local_jacobians`)."""
    found = _relative(rotation, position, False)
    return None if found is None else found[0]


def se3_relative_linearisation(rotation: torch.Tensor, position: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The relative vectors (as :func:`se3_relative`) and their Jacobians ``(*B, K - 1, 6, 6)`` with
    respect to a left increment of the later pose (``SE3Spline._relative_jacobians``; the earlier
    pose's is their negative) by the C loop, or None where it does not apply."""
    return _relative(rotation, position, True)


def _relative(rotation: torch.Tensor, position: torch.Tensor, jacobians: bool) -> tuple[torch.Tensor, torch.Tensor | None] | None:
    if not _applies([rotation, position], 1):
        return None
    if rotation.ndim < 3 or rotation.shape[-2:] != (3, 3) or position.shape[-1:] != (3,) or rotation.shape[-3] < 1:
        shapes = f"{tuple(rotation.shape)} and {tuple(position.shape)}"
        raise ValueError(f"expected rotations (..., K, 3, 3) and positions (..., K, 3), got {shapes}")
    batch = broadcast_shapes(rotation.shape[:-2], position.shape[:-1])
    rotation, position = rotation.expand(*batch, 3, 3).contiguous(), position.expand(*batch, 3).contiguous()
    *leading, knots = batch
    relative, later = _empty(*leading, knots - 1, 6), _empty(*leading, knots - 1, 6, 6) if jacobians else None
    sizes = (math.prod(leading), knots, torch.get_num_threads())
    if jacobians:
        status = _library.torchspline_se3_relative_linearisation(
            *sizes, rotation.data_ptr(), position.data_ptr(), relative.data_ptr(), later.data_ptr()
        )
    else:
        status = _library.torchspline_se3_relative(*sizes, rotation.data_ptr(), position.data_ptr(), relative.data_ptr())
    if status != 0:
        raise RuntimeError(f"native relative vectors failed with status {status}")
    return relative, later


def pose_residuals(
    pose: torch.Tensor, measured: torch.Tensor, weight: torch.Tensor, sigmas: tuple[float, float], jacobians: bool
) -> tuple[torch.Tensor, torch.Tensor | None] | None:
    """The mocap pose term's weighted residuals ``(B, R, 6)`` (position, rotation) and, with
    ``jacobians``, their derivatives ``(B, R, 6, 6)`` in the spline outputs ``[e, p]`` (as
    ``torchspline.residuals.pose_rows``) by the C loop (``_native_control.c``), or None where it does
    not apply (as for :func:`se3_local_jacobians`).

    Args:
        pose: the spline's poses at the rows' times, ``(B, R, 4, 4)``.
        measured: the measured poses, ``(B, R, 4, 4)``.
        weight: the rows' constant weights, ``(B, R, 6)``.
        sigmas: the position's (m) and rotation's (rad) sigmas.
        jacobians: False for the residuals alone.
    """
    if not _applies([pose, measured, weight], 1):
        return None
    rows = weight.shape[:-1]
    for x, shape in ((pose, (*rows, 4, 4)), (measured, (*rows, 4, 4)), (weight, (*rows, 6))):
        if tuple(x.shape) != shape:  # the C loop reads them unchecked
            raise ValueError(f"expected a tensor of shape {shape}, got {tuple(x.shape)}")
    rotation, position = pose[..., :3, :3].contiguous(), pose[..., :3, 3].contiguous()
    measured, weight = measured.contiguous(), weight.contiguous()
    residual, d_outputs = _empty(*rows, 6), _empty(*rows, 6, 6) if jacobians else None
    status = _library.torchspline_pose_residuals(
        math.prod(rows),
        torch.get_num_threads(),
        *(x.data_ptr() for x in (rotation, position, measured, weight)),
        float(sigmas[0]),
        float(sigmas[1]),
        residual.data_ptr(),
        None if d_outputs is None else d_outputs.data_ptr(),
    )
    if status != 0:
        raise RuntimeError(f"native pose residuals failed with status {status}")
    return residual, d_outputs


def banded_solve(band: torch.Tensor, rhs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``H^-1 rhs`` for the symmetric positive-definite matrices ``H`` whose upper block band is ``band``
    ``(*B, K, W, b, b)`` (:class:`~torchspline.solvers.banded.BlockBandedMatrix`), for ``C``
    right-hand sides ``rhs`` ``(*B, K, b, C)``, by a scalar band Cholesky factorisation in C
    (``_native_banded.c``); ``(x (*B, K, b, C), ok (*B,))`` with ``ok`` False (and ``x`` NaN) where
    ``H`` is not positive definite, or None where the C code does not apply (as for
    :func:`se3_local_jacobians`; the order limit aside).

    The grouped factorisation in torch (:func:`~torchspline.solvers.banded.block_banded_cholesky_ex`)
    spends its time on per-step overhead and on the zeros of its dense 48 x 48 groups:
    ``bordered_solve_ex`` of 8 x 203 knots with 16 columns took 27 ms that way (docs/benchmarks.md has
    this one's figure).
    """
    if not _applies([band, rhs], 1):
        return None
    # The C loop reads b x b blocks: a (..., b, c) band with c < b was read past its end, c > b misread.
    if band.ndim < 4 or band.shape[-1] != band.shape[-2]:
        raise ValueError(f"expected a band of shape (..., K, W, b, b), got {tuple(band.shape)}")
    *batch, knots, width, block, _ = band.shape
    if tuple(rhs.shape[:-1]) != (*batch, knots, block):
        raise ValueError(f"expected rhs of shape {(*batch, knots, block, 'C')}, got {tuple(rhs.shape)}")
    columns = rhs.shape[-1]
    band, rhs = band.contiguous(), rhs.contiguous()
    x = _empty(*rhs.shape)
    ok = torch.empty(batch, dtype=torch.int64, device="cpu")
    elements = ok.numel()
    status = _library.torchspline_banded_solve(
        elements, knots, width, block, columns, torch.get_num_threads(), band.data_ptr(), rhs.data_ptr(), x.data_ptr(), ok.data_ptr()
    )
    if status != 0:
        raise RuntimeError(f"native banded solve failed with status {status}")
    return x, ok.bool()


def _tensors(d_local: torch.Tensor | DeferredJacobians) -> list[torch.Tensor]:
    return [d_local.inputs.basis, *d_local.inputs.control] if isinstance(d_local, DeferredJacobians) else [d_local]


class ChainedJacobian(NamedTuple):
    """Rows' Jacobians ``J = d_outputs @ d_local[query][outputs]`` through the spline outputs'
    Jacobians, for :func:`normal_equations` to form row by row instead of storing them.

    Attributes:
        d_outputs: ``(B, R, d, k)``, each row's derivative in ``k`` of its query's outputs.
        d_local: ``(Q, n, 6 N)``, each query's ``n`` outputs' derivatives in its control poses, or
            a :class:`DeferredJacobians` of shape ``(*Q, n, 6 N)`` (its queries flattened).
        outputs: int64 ``(k,)``, which of the ``n`` outputs.
        query: int64 ``(B, R)``, each row's query, in ``[0, Q)``.
    """

    d_outputs: torch.Tensor
    d_local: torch.Tensor | DeferredJacobians
    outputs: torch.Tensor
    query: torch.Tensor

    def local(self) -> torch.Tensor:
        """``d_local`` as a tensor ``(Q, n, 6 N)``."""
        d_local = self.d_local.materialise() if isinstance(self.d_local, DeferredJacobians) else self.d_local
        return d_local.reshape(-1, *d_local.shape[-2:])

    def product(self) -> torch.Tensor:
        """The Jacobians themselves, ``(B, R, d, 6 N)`` (the torch path)."""
        local = self.local()[:, self.outputs][self.query]  # (B, R, k, 6 N)
        return self.d_outputs @ local


def normal_equations(
    segment: torch.Tensor,
    jacobian: torch.Tensor | ChainedJacobian,
    residual: torch.Tensor,
    global_jacobian: torch.Tensor,
    band: torch.Tensor,
    gradient: torch.Tensor,
    border: torch.Tensor,
    corner: torch.Tensor,
    global_gradient: torch.Tensor,
) -> bool:
    """Add residual rows' Gauss-Newton sums in place by the C loop (``_native_normal.c``): ``J^T J``
    to ``band``, ``J^T r`` to ``gradient``, ``J^T J_g`` to ``border``, ``J_g^T J_g`` to ``corner``
    and ``J_g^T r`` to ``global_gradient``; False (nothing added) where the C code does not apply (as
    for :func:`se3_local_jacobians`).

    What :class:`~torchspline.solvers.banded.SegmentBins` and two einsums do for the solvers in
    torch, without binning the rows (gathers, padding) or forming the ``(6 N)^2`` products per bin:
    rows of a segment are summed where they come, consecutive rows of one segment into one local
    matrix. A :class:`ChainedJacobian` is multiplied out row by row, never stored: the solvers'
    first pass gives each query's outputs' Jacobians, a closed-form term each row's derivative in
    those outputs.

    Args:
        segment: int64 ``(B, R)``, each row's first control pose, in ``[0, K - N]``.
        jacobian: ``(B, R, d, 6 N)``, with respect to the ``N`` control poses from the segment on,
            or a :class:`ChainedJacobian` of them.
        residual: ``(B, R, d)``.
        global_jacobian: ``(B, R, d, G)``, with respect to ``G`` other parameters (``G`` may be 0).
        band: ``(B, K, N, 6, 6)`` (:class:`~torchspline.solvers.banded.BlockBandedMatrix`), contiguous.
        gradient: ``(B, 6 K)``, contiguous.
        border: ``(B, 6 K, G)``, contiguous.
        corner: ``(B, G, G)``, contiguous.
        global_gradient: ``(B, G)``, contiguous.

    Raises:
        ValueError: a segment outside ``[0, K - N]``, a chained output or query out of range, or
            outputs of other shapes or not contiguous.
    """
    outputs = [band, gradient, border, corner, global_gradient]
    chained = isinstance(jacobian, ChainedJacobian)
    floats = [jacobian.d_outputs, *_tensors(jacobian.d_local)] if chained else [jacobian]
    if not _applies([*floats, residual, global_jacobian, *outputs], 1):
        return False
    batch, rows, d = residual.shape
    if batch * rows * d == 0:  # no rows: nothing to add (an empty tensor's NULL pointer would read as absent)
        return True
    width = jacobian.d_local.shape[-1] if chained else jacobian.shape[-1]
    knots, order, g = band.shape[1], width // 6, global_jacobian.shape[-1]
    # The C loop reads these unchecked: every shape is checked here.
    inputs = [(residual, (batch, rows, d), "residual"), (global_jacobian, (batch, rows, d, g), "global_jacobian")]
    deferred = chained and isinstance(jacobian.d_local, DeferredJacobians)
    if chained:
        k = jacobian.outputs.shape[-1]
        inputs += [(jacobian.d_outputs, (batch, rows, d, k), "d_outputs"), (jacobian.outputs, (k,), "outputs")]
        inputs += [(jacobian.query, (batch, rows), "query")]
        if not deferred:
            inputs += [(jacobian.d_local, (jacobian.d_local.shape[0], jacobian.d_local.shape[-2], width), "d_local")]
            if jacobian.d_local.ndim != 3:
                raise ValueError(f"expected d_local of shape (Q, n, 6 N), got {tuple(jacobian.d_local.shape)}")
        elif jacobian.d_local.inputs.knots != knots:
            raise ValueError(f"expected deferred Jacobians of a spline of {knots} knots, got {jacobian.d_local.inputs.knots}")
    else:
        inputs += [(jacobian, (batch, rows, d, width), "jacobian")]
    inputs += [(segment, (batch, rows), "segment")]
    expected = [(batch, knots, order, 6, 6), (batch, 6 * knots), (batch, 6 * knots, g), (batch, g, g), (batch, g)]
    for x, shape, name in inputs:
        if tuple(x.shape) != shape:
            raise ValueError(f"expected {name} of shape {shape}, got {tuple(x.shape)}")
    if width % 6 or any(x.dtype != torch.int64 for x in ([segment, jacobian.outputs, jacobian.query] if chained else [segment])):
        raise ValueError(f"expected 6 N Jacobian columns and int64 indices, got {width} columns")
    for out, shape, name in zip(outputs, expected, ("band", "gradient", "border", "corner", "global_gradient")):
        if tuple(out.shape) != shape or not out.is_contiguous():
            raise ValueError(f"expected {name} contiguous of shape {shape}, got {tuple(out.shape)} (contiguous: {out.is_contiguous()})")
    spline = None
    if chained:
        d_outputs, picked, query = jacobian.d_outputs.contiguous(), jacobian.outputs.contiguous(), jacobian.query.contiguous()
        if deferred:
            spline, d_local = jacobian.d_local.structure(), None
            sizes = (d_outputs.shape[-1], jacobian.d_local.shape[-2], spline.queries)
        else:
            d_local = jacobian.d_local.contiguous()
            sizes = (d_outputs.shape[-1], d_local.shape[-2], d_local.shape[0])
        rows_of = [None, d_outputs, d_local, picked, query]
    else:
        sizes = (0, 0, 0)
        rows_of = [jacobian.contiguous(), None, None, None, None]
    inputs = [segment.contiguous(), *rows_of, residual.contiguous(), global_jacobian.contiguous()]
    pointers = [None if x is None else x.data_ptr() for x in (*inputs, *outputs)]
    pointers.insert(4, None if spline is None else ctypes.addressof(spline))  # after d_local
    status = _library.torchspline_normal_equations(batch, rows, knots, order, d, g, torch.get_num_threads(), *sizes, *pointers)
    if status == 3:
        raise ValueError(f"segments must lie in [0, {knots - order}], got [{int(segment.min())}, {int(segment.max())}]")
    if status == 4:
        raise ValueError(f"expected chained outputs in [0, {sizes[1]}) and queries in [0, {sizes[2]})")
    if status != 0:
        raise RuntimeError(f"native normal equations failed with status {status}")
    return True


class ImuRows(NamedTuple):
    """:func:`imu_linearised`'s results per sample, ``(B, R, ...)``: the weighted residual ``(6)``
    and its Jacobians in the spline outputs ``[e, omega, alpha, a]`` ``(6, 12)``, the extrinsic's
    tangent ``(6, 6)`` (None when not asked for), gravity's parameter ``(6, G)`` (None likewise) and
    each bias ``(6, 3)``; the Jacobians all None for residuals only."""

    residual: torch.Tensor
    d_outputs: torch.Tensor | None
    d_extrinsic: torch.Tensor | None
    d_gravity: torch.Tensor | None
    d_gyroscope_bias: torch.Tensor | None
    d_accelerometer_bias: torch.Tensor | None


def imu_linearised(
    evaluation: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
    measured: tuple[torch.Tensor, torch.Tensor],
    weight: torch.Tensor,
    imu: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
    left_jacobian: torch.Tensor | None,
    gravity_jacobian: torch.Tensor | None,
    sigmas: tuple[float, float],
    jacobians: bool = True,
) -> ImuRows | None:
    """The IMU term's closed-form linearisation (:meth:`torchspline.imu.ImuModel.linearised_residuals`)
    by the C loop (``_native_imu.c``), or None where it does not apply (as for
    :func:`se3_local_jacobians`). In torch the formulas are some 60 elementwise operations and small
    products over all samples; per sample in C they stay in registers.

    Args:
        evaluation: the spline at the samples' times, ``(B, R, ...)``: ``R_world_body`` ``(3, 3)``,
            body angular velocity, body angular acceleration and world acceleration ``(3)``.
        measured: gyroscope and accelerometer readings, ``(B, R, 3)``.
        weight: the rows' constant weights ``(B, R, 6)`` (as ``TermLinearisation.scaled``).
        imu: per batch element ``R_body_imu`` ``(B, 3, 3)``, the lever, gravity and the two biases
            ``(B, 3)``.
        left_jacobian: ``J_l`` of the extrinsic's tangent ``(B, 6, 6)``, None when not estimated.
        gravity_jacobian: gravity's derivative in its parameter ``(B, 3, G)``, None when not estimated.
        sigmas: the gyroscope's and accelerometer's discrete sigmas.
        jacobians: False for the residuals only (the Jacobians' fields are then None).
    """
    inputs = [*evaluation, *measured, weight, *imu] + [x for x in (left_jacobian, gravity_jacobian) if x is not None]
    if not _applies(inputs, 1):
        return None
    batch, rows = weight.shape[:2]
    gravity_cols = 0 if gravity_jacobian is None else gravity_jacobian.shape[-1]
    checks = [(x, (batch, rows, 3, 3) if i == 0 else (batch, rows, 3)) for i, x in enumerate([*evaluation, *measured])]
    checks += [(weight, (batch, rows, 6)), (imu[0], (batch, 3, 3))] + [(x, (batch, 3)) for x in imu[1:]]
    checks += [(left_jacobian, (batch, 6, 6)), (gravity_jacobian, (batch, 3, gravity_cols))]
    for x, shape in checks:
        if x is not None and tuple(x.shape) != shape:
            raise ValueError(f"expected a tensor of shape {shape}, got {tuple(x.shape)}")
    contiguous = [None if x is None else x.contiguous() for x in [*evaluation, *measured, weight, *imu, left_jacobian, gravity_jacobian]]
    if jacobians:
        out = ImuRows(
            _empty(batch, rows, 6),
            _empty(batch, rows, 6, 12),
            None if left_jacobian is None else _empty(batch, rows, 6, 6),
            None if gravity_jacobian is None else _empty(batch, rows, 6, gravity_cols),
            _empty(batch, rows, 6, 3),
            _empty(batch, rows, 6, 3),
        )
    else:
        out = ImuRows(_empty(batch, rows, 6), None, None, None, None, None)
    pointers = [None if x is None else x.data_ptr() for x in contiguous]
    outputs = [None if x is None else x.data_ptr() for x in out]
    status = _library.torchspline_imu_linearised(
        batch, rows, gravity_cols, torch.get_num_threads(), *pointers, float(sigmas[0]), float(sigmas[1]), *outputs
    )
    if status != 0:
        raise RuntimeError(f"native IMU linearisation failed with status {status}")
    return out


def lagrange4(stencil: torch.Tensor, weights: torch.Tensor, values: torch.Tensor) -> torch.Tensor | None:
    """``_preintegration._Lookup`` by the C loop (``_native_window.c``): ``values`` ``(N, C)``
    interpolated with ``weights`` ``(*Q, 4)`` at the samples ``stencil`` (int64 ``(*Q, 4)``), ``(*Q,
    C)``; None where it does not apply (as for :func:`se3_local_jacobians`)."""
    if not _applies([weights, values], 1):
        return None
    if values.ndim != 2 or weights.shape[-1:] != (4,) or stencil.shape != weights.shape or stencil.dtype != torch.int64:
        shapes = f"{tuple(values.shape)}, {tuple(stencil.shape)} ({stencil.dtype}) and {tuple(weights.shape)}"
        raise ValueError(f"expected values (N, C), an int64 stencil and weights (*Q, 4), got {shapes}")
    stencil, weights, values = stencil.contiguous(), weights.contiguous(), values.contiguous()
    out = _empty(*weights.shape[:-1], values.shape[-1])
    pointers = [x.data_ptr() for x in (stencil, weights, values, out)]
    if _library.torchspline_lagrange4(weights.numel() // 4, values.shape[-1], values.shape[0], *pointers) != 0:
        raise ValueError(f"expected stencil entries in [0, {values.shape[0]})")
    return out


def prefix_products3(matrices: torch.Tensor) -> torch.Tensor | None:
    """``_preintegration._prefix_products`` by the C loop: ``M_0 M_1 ... M_k`` of ``matrices``
    ``(N, 3, 3)``, ``(N, 3, 3)``, one product after another (a few microseconds for a window's 400
    samples, where the doubling's log2(N) batched products and concatenations took 0.65 ms); None
    where it does not apply."""
    if not _applies([matrices], 1):
        return None
    if matrices.ndim != 3 or matrices.shape[-2:] != (3, 3):
        raise ValueError(f"expected matrices (N, 3, 3), got {tuple(matrices.shape)}")
    matrices = matrices.contiguous()
    out = _empty(*matrices.shape)
    _library.torchspline_prefix_products3(matrices.shape[0], matrices.data_ptr(), out.data_ptr())
    return out


def hermite(
    interval: torch.Tensor, basis: torch.Tensor, h: torch.Tensor, position: torch.Tensor, velocity: torch.Tensor
) -> torch.Tensor | None:
    """``_preintegration._hermite`` by the C loop: the cubic Hermite of ``position`` ``(N, C)`` with
    slopes ``velocity`` ``(N, C)`` at queries in the intervals ``interval`` (int64 ``(Q,)``) with the
    basis ``(4, Q, 1)`` and interval lengths ``h`` ``(Q, 1)``, ``(Q, C)``; None where it does not apply."""
    if not _applies([basis, h, position, velocity], 1):
        return None
    queries = interval.shape[0]
    if (
        interval.ndim != 1 or interval.dtype != torch.int64 or basis.shape != (4, queries, 1) or h.shape != (queries, 1)
        or position.ndim != 2 or velocity.shape != position.shape
    ):  # fmt: skip
        shapes = ", ".join(str(tuple(x.shape)) for x in (interval, basis, h, position, velocity))
        raise ValueError(f"expected an int64 interval (Q,), basis (4, Q, 1), h (Q, 1) and position and velocity (N, C), got {shapes}")
    tensors = [x.contiguous() for x in (interval, basis, h, position, velocity)]
    out = _empty(queries, position.shape[-1])
    pointers = [x.data_ptr() for x in (*tensors, out)]
    if _library.torchspline_hermite(queries, position.shape[-1], position.shape[0], *pointers) != 0:
        raise ValueError(f"expected intervals in [0, {position.shape[0] - 2}]")
    return out


def so3_exp(omega: torch.Tensor, jacobian: bool) -> tuple[torch.Tensor, torch.Tensor | None] | None:
    """:func:`torchspline.lie.exp_and_right_jacobian_so3` (with ``jacobian``; else :func:`~torchspline.lie.exp_so3`
    and None) of rotation vectors ``omega`` ``(..., 3)`` by the C loop, ``(..., 3, 3)`` each: for a
    window's 3,000 rays some 20 us, where the two take 1 ms in torch (about 30 operations each, on
    tensors too small for their cost to be the arithmetic); None where it does not apply."""
    if not _applies([omega], 1):
        return None
    if omega.shape[-1:] != (3,):
        raise ValueError(f"expected rotation vectors (..., 3), got {tuple(omega.shape)}")
    omega = omega.contiguous()
    rotation = _empty(*omega.shape, 3)
    right = _empty(*omega.shape, 3) if jacobian else None
    _library.torchspline_so3_exp(omega.numel() // 3, omega.data_ptr(), rotation.data_ptr(), None if right is None else right.data_ptr())
    return rotation, right
