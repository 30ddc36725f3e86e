r"""Uniform cumulative B-splines on SE(3) and on SO(3)×R³, and Euclidean B-splines.

Spline Fusion (Lovegrove, Patron-Perez, Sibley, BMVC 2013, eq. 3-5) writes a trajectory as

.. math:: T(u) = T_{s} \prod_{j=1}^{N-1} \exp\big(\tilde B_j(u)\, d_{s+j}\big), \qquad
          d_{k} = \log(T_{k-1}^{-1} T_{k})

with :math:`\tilde B_j` the cumulative basis (:mod:`torchspline.basis`). :class:`SE3Spline` does this on
SE(3); :class:`SplitSpline` does it on SO(3) and uses an ordinary B-spline for the position, as basalt's
``Se3Spline`` does. Time derivatives use the recurrences of Sommer et al. (CVPR 2020), in
``torchspline._kernels``.

Time (as in basalt-headers): control poses are spaced ``dt`` seconds from ``t0``; time ``t`` falls in
segment ``s = floor((t - t0) / dt)`` at ``u = (t - t0) / dt - s``, and segment ``s`` uses control poses
``s … s + order - 1``. A spline of ``K`` control poses is valid on ``[t0, t0 + (K - order + 1) dt]``,
the end included (evaluated in the last segment at ``u = 1``); times within 1e-9 knot intervals of
either end count as the end, to absorb the rounding of ``t0 + n dt``. Times are float64 seconds, or
int64 nanoseconds (then ``t0`` is rounded to whole nanoseconds, the difference is taken in integers,
and the whole nanosecond nearest either end counts as the end).

Parametrisation. Each spline keeps a buffer of reference control poses and a parameter
``control_tangent`` of shape ``(..., K, 6)`` (``[upsilon, omega]``) holding left increments:
control pose ``k`` is :math:`\exp(\delta_k)\,T^{ref}_k` (SE3Spline) or
:math:`(\exp(\delta\omega_k)\,R^{ref}_k,\; p^{ref}_k + \delta\upsilon_k)` (SplitSpline). The
increments start at zero, so their logs never wrap at :math:`\pi` however often the trajectory
turns; ``recenter_()`` folds them into the references between solver steps.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import platform
from collections.abc import Callable, Iterator
from fractions import Fraction
from typing import NamedTuple

import torch
from torch import nn

from . import _kernels, _native
from ._local_jacobians import se3_local_jacobians
from ._validation import as_finite_float, check_positive, check_shape
from .basis import basis_polynomials, blending_rows, check_order
from .errors import ShapeError, TimeRangeError
from .lie import (
    adjoint_se3_parts,
    cross3,
    exp_so3,
    left_perturb_parts,
    log_se3_parts,
    log_so3,
    mat_t_vec,
    matmul3,
    pose_from_parts,
    right_jacobian_inverse_se3,
    right_jacobian_inverse_so3,
)

__all__ = ["SplineEvaluation", "RdEvaluation", "SE3Spline", "SplitSpline", "RdSpline", "compiled_kernels"]


class SplineEvaluation(NamedTuple):
    """What :meth:`SE3Spline.evaluate` returns; fields not asked for are None.

    Attributes:
        pose: ``T_world_body``, shape ``(..., M, 4, 4)``.
        angular_velocity_body: :math:`\\omega` with :math:`\\dot R = R [\\omega]_\\times` (rad/s), ``(..., M, 3)``.
        angular_acceleration_body: :math:`\\dot\\omega` (rad/s²), ``(..., M, 3)``.
        velocity_world: time derivative of the body origin in the world frame (m/s), ``(..., M, 3)``.
        acceleration_world: its second derivative (m/s²), ``(..., M, 3)``.
    """

    pose: torch.Tensor
    angular_velocity_body: torch.Tensor | None = None
    angular_acceleration_body: torch.Tensor | None = None
    velocity_world: torch.Tensor | None = None
    acceleration_world: torch.Tensor | None = None


class RelativeLinearisation(NamedTuple):
    """The vectors a Lie spline's product formula blends between consecutive control poses, and their
    derivatives with respect to left increments of both poses (see ``evaluate_local``).

    Attributes:
        relative: ``(..., K - 1, 6)``.
        jacobian_earlier: ``(..., K - 1, 6, 6)``, with respect to the earlier pose's increment.
        jacobian_later: ``(..., K - 1, 6, 6)``, with respect to the later pose's increment.
    """

    relative: torch.Tensor
    jacobian_earlier: torch.Tensor
    jacobian_later: torch.Tensor


class RdEvaluation(NamedTuple):
    """What :meth:`RdSpline.evaluate` returns; derivatives not asked for are None.

    Attributes:
        value: shape ``(..., M, D)``.
        first_derivative: per second, ``(..., M, D)``.
        second_derivative: per second squared, ``(..., M, D)``.
    """

    value: torch.Tensor
    first_derivative: torch.Tensor | None = None
    second_derivative: torch.Tensor | None = None


_EAGER: dict[str, Callable[..., object]] = {"lie": _kernels.evaluate_lie, "rd": _kernels.evaluate_rd}

_EPSILON = torch.finfo(torch.float64).eps
_COMPILED: dict[str, Callable[..., object]] = {}

# The compiled_kernels() blocks open in this thread (or task), innermost last: one entry per block, so
# that blocks which end out of order (an ExitStack, generators), threads and one instance entered twice
# each get their own kernels back. A global dict saved and restored per instance leaked the compiled
# kernels to the whole process in each of those cases.
_BLOCKS: contextvars.ContextVar[tuple[_Block, ...]] = contextvars.ContextVar("torchspline_compiled_kernels", default=())


class _Block:
    def __init__(self, owner: compiled_kernels, enabled: bool) -> None:
        self.owner, self.enabled = owner, enabled


def _compiled_active() -> bool:
    """Whether the innermost compiled_kernels() block open here compiles."""
    blocks = _BLOCKS.get()
    return bool(blocks) and blocks[-1].enabled


def _kernel(name: str) -> Callable[..., object]:
    """The kernel ``name`` ("lie", "rd") that the compiled_kernels() blocks open here select."""
    return _COMPILED[name] if _compiled_active() else _EAGER[name]


def _compile(eager: Callable[..., object]) -> Callable[..., object]:
    """``eager`` through torch.compile, with torch's donated buffers off for the process: by default a
    compiled backward reuses the forward's saved tensors, and a second backward (retain_graph,
    create_graph: the implicit gradients' Hessian-vector products) raised where the eager kernel gives
    it. The setting is read when a graph compiles and again at each backward (a graph compiled without
    donated buffers still raised while it was on), so it cannot be scoped to the kernels' own calls."""
    import torch._functorch.config as functorch_config

    functorch_config.donated_buffer = False
    return torch.compile(eager, dynamic=True, options=_compile_options())


def _compile_options() -> dict[str, object]:
    # On x86-64, inductor's default AVX-512 width holds each float64 value in two registers and the
    # large fused kernel spills: measured 500 ns per query (float64 SE3, 2 derivatives) against 115-180
    # ns with 256-bit vectors; float32 is unaffected (85-95 ns either way). benchmarks/spline_eval.py.
    if platform.machine().lower() in ("x86_64", "amd64"):
        return {"cpp.simdlen": 256}
    return {}


class compiled_kernels:
    """Context manager that runs spline evaluation through ``torch.compile`` inside its block.

    The eager kernels always work and are the default; compiled ones fuse the per-query arithmetic
    into one loop and are many times faster on large query batches (``docs/benchmarks.md``). The first
    evaluation per order, dtype, number of derivatives, number of batch dims and grad mode compiles,
    which takes tens of seconds to minutes (the numbers of queries and of control poses are dynamic);
    later ones reuse the compiled code. After 8 graphs of one kernel (torch._dynamo's recompile limit)
    new shapes run eager, with the same values.
    Gradients flow through compiled kernels as through eager ones, a second backward included: the
    first block that compiles turns torch's donated buffers off for the process
    (``torch._functorch.config.donated_buffer = False``, a memory saving of compiled backward passes
    that refuses a second backward).

    The setting holds for the thread (or asyncio task) that opened the block, for as long as that block
    is open; blocks may nest, end out of order, and be opened again by the same instance.

    Args:
        enabled: False runs the eager kernels inside the block (e.g. to compare).

    Example:
        >>> poses = torch.eye(4, dtype=torch.float64).repeat(4, 1, 1)
        >>> spline = SE3Spline.from_poses(poses, dt=0.1)
        >>> with compiled_kernels(enabled=False):
        ...     spline.evaluate(torch.tensor([0.05], dtype=torch.float64)).pose.shape
        torch.Size([1, 4, 4])
    """

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled

    def __enter__(self) -> compiled_kernels:
        if self.enabled:
            for name, eager in _EAGER.items():
                if name not in _COMPILED:
                    _COMPILED[name] = _compile(eager)
        _BLOCKS.set((*_BLOCKS.get(), _Block(self, self.enabled)))
        return self

    def __exit__(self, *exc: object) -> None:
        # This instance's innermost block in this thread or task (one instance may be open in several).
        blocks = _BLOCKS.get()
        last = max(i for i, b in enumerate(blocks) if b.owner is self)
        _BLOCKS.set(blocks[:last] + blocks[last + 1 :])


def _check_derivatives(derivatives: int) -> None:
    if isinstance(derivatives, bool) or derivatives not in (0, 1, 2):
        raise ShapeError(f"derivatives must be 0, 1 or 2, got {derivatives!r}")


def _as_seconds(value: object, name: str, positive: bool) -> float:
    """A Python float from a number, numpy scalar or one-element tensor, or a ShapeError."""
    if positive:
        return check_positive(value, name, " of seconds", ShapeError)
    seconds = as_finite_float(value)
    if not math.isfinite(seconds):
        raise ShapeError(f"{name} must be a finite number of seconds, got {value!r}")
    return seconds


class _UniformSpline(nn.Module):
    """Time bookkeeping shared by all splines: knot spacing, start, order, segment lookup."""

    def __init__(self, num_knots: int, dt: float, t0: float, order: int) -> None:
        super().__init__()
        check_order(order)
        if num_knots < order:
            raise ShapeError(f"a spline of order {order} needs at least {order} control points, got {num_knots}")
        self.order = order
        self.dt = _as_seconds(dt, "dt", positive=True)
        self.t0 = _as_seconds(t0, "t0", positive=False)
        self.num_knots = num_knots
        self._sequence_segments: torch.Tensor | None = None
        self._out_of_range: torch.Tensor | None = None  # set inside out_of_range_sequences()

    @property
    def sequence_segments(self) -> torch.Tensor | None:
        """Each sequence's own number of segments, int64 ``batch`` (None: all of them), for a batch of
        sequences padded to the longest: times past a sequence's own end (``t0 + n dt``) are outside
        its range, as they would be for the sequence alone, though the padding knots could be read."""
        return self._sequence_segments

    @sequence_segments.setter
    def sequence_segments(self, segments: torch.Tensor | None) -> None:
        if segments is not None:
            if not isinstance(segments, torch.Tensor) or tuple(segments.shape) != tuple(self.batch_shape):
                shape = tuple(segments.shape) if isinstance(segments, torch.Tensor) else type(segments).__name__
                raise ShapeError(f"sequence_segments must be an int64 tensor of the batch shape {tuple(self.batch_shape)}, got {shape}")
            if segments.dtype != torch.int64 or bool(((segments < 1) | (segments > self.num_segments)).any()):
                raise ShapeError(f"sequence_segments must be int64 counts in [1, {self.num_segments}], got {segments.tolist()}")
            segments = segments.detach()
        self._sequence_segments = segments

    @property
    def num_segments(self) -> int:
        """Number of segments, ``K - order + 1``."""
        return self.num_knots - self.order + 1

    @property
    def time_range(self) -> tuple[float, float]:
        """``(t_start, t_end)`` in seconds; both ends are valid query times."""
        return self.t0, self.t0 + self.num_segments * self.dt

    def knot_time(self, k: int | torch.Tensor) -> float | torch.Tensor:
        """Time (s) at which segment ``k`` starts, ``t0 + k dt``."""
        return self.t0 + k * self.dt

    def normalised_time(self, t: torch.Tensor | list[float]) -> torch.Tensor:
        """``(t - t0) / dt`` in float64 after checking dtype, shape and range.

        Args:
            t: shape ``(M,)`` or ``(..., M)``; float64 seconds or int64 nanoseconds.

        Returns:
            float64, the shape of ``t``, in ``[0, num_segments]``.

        Raises:
            ShapeError: a scalar or a dtype other than float64 and int64.
            TimeRangeError: a time outside :attr:`time_range` (or past its sequence's
                :attr:`sequence_segments`) or a non-finite time, unless inside
                :meth:`out_of_range_sequences`.
        """
        if not isinstance(t, torch.Tensor):
            t = torch.as_tensor(t, dtype=torch.float64)
        if t.ndim == 0:
            raise ShapeError("t must have shape (M,) or (..., M), got a scalar; use t.reshape(1)")
        start, end = self.time_range
        # Slack for rounding: a billionth of a knot interval, and a few ulps of the times themselves, in
        # knots (t0 + n dt minus t0 is off by an ulp of t0, not of n dt: at an epoch's 1.4e9 s, 0.1 s
        # knots, the documented end came out 4.8e-7 knots past it and was refused; a float t0 misses an
        # int64 stamp by up to 120 ns).
        slack = 1e-9 + 4.0 * _EPSILON * max(abs(start), abs(end)) / self.dt
        below = above = slack
        if t.dtype == torch.int64:
            # t0's own value in whole nanoseconds, exactly: round(t0 * 1e9) rounded it once more to a
            # multiple of 256 ns at an epoch's 1.4e9 s.
            exact = Fraction(self.t0) * 1_000_000_000
            origin = round(exact)
            x = (t - origin).to(torch.float64) / (self.dt * 1e9)
            unit = "ns"
            # The whole nanosecond nearest either end is in range: the stamp within half a nanosecond of
            # it, measured from the exact t0, not from the rounded origin. An end t0 + n dt between two
            # nanoseconds had been refused its nearest stamp (66666667 ns for 2/30 s, 1/30 s knots).
            offset = float(exact - origin)
            below, above = slack + (0.5 - offset) / (self.dt * 1e9), slack + (0.5 + offset) / (self.dt * 1e9)
        elif t.dtype == torch.float64:
            x = (t - self.t0) / self.dt
            unit = "s"
        else:
            raise ShapeError(f"t must be float64 seconds or int64 nanoseconds, got dtype {t.dtype}")
        if self._sequence_segments is None:
            upper: torch.Tensor | int = self.num_segments
        else:  # (*B, 1) against t (*Bt, M), the batch dims aligned from the right as in evaluation
            upper = self._sequence_segments.to(x.device).unsqueeze(-1)
        outside = ~((x >= -below) & (x <= upper + above))  # NaN counts as outside
        if self._out_of_range is not None:
            self._flag_sequences(outside)
            return x.nan_to_num(0.0).clamp(0.0, float(self.num_segments))
        if outside.any():
            bad = t.expand(outside.shape)[outside].flatten()[0].item()
            own = "" if self._sequence_segments is None else " or past its sequence's own end (sequence_segments)"
            raise TimeRangeError(
                f"t = {bad} {unit} is outside the spline's time range [{start!r}, {end!r}] s{own} "
                f"(t0 = {self.t0!r} s, dt = {self.dt!r} s, {self.num_knots} control points of order {self.order})"
            )
        return x.clamp(0.0, float(self.num_segments))

    def _flag_sequences(self, outside: torch.Tensor) -> None:
        """Marks in ``_out_of_range`` ``(*B)`` the sequences of ``outside`` ``(*Bt, M)`` (batch dims
        aligned from the right) with a time outside; dims of ``Bt`` beyond ``B`` fold into their
        sequences, dims of size 1 or missing flag every sequence."""
        flags = self._out_of_range
        hit = outside.any(-1)
        extra = hit.ndim - flags.ndim
        if extra > 0:
            hit = hit.flatten(0, extra - 1).any(0)
        flags |= hit.to(flags.device)


def _hat_times(w: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """``hat(w) @ rotation`` for ``w`` ``(..., 3)``: the cross product of ``w`` with each column."""
    return cross3(w.unsqueeze(-2), rotation.mT).mT


class _LieSpline(_UniformSpline):
    """Shared parts of :class:`SE3Spline` and :class:`SplitSpline`."""

    #: The product formula the evaluation kernel applies, "se3" or "split".
    kernel_kind = ""

    def __init__(self, reference_poses: torch.Tensor, dt: float, t0: float = 0.0, order: int = 4) -> None:
        sizes = check_shape(reference_poses, "reference_poses", ("...", "K", 4, 4))
        super().__init__(sizes["K"], dt, t0, order)
        self.register_buffer("reference_poses", reference_poses.detach().clone())
        self.control_tangent = nn.Parameter(
            torch.zeros(*reference_poses.shape[:-2], 6, dtype=reference_poses.dtype, device=reference_poses.device)
        )

    @classmethod
    def from_poses(cls, poses: torch.Tensor, dt: float, t0: float = 0.0, order: int = 4):
        """A spline whose control poses are ``poses``.

        Args:
            poses: control poses ``T_world_body``, shape ``(..., K, 4, 4)`` with K >= order.
            dt: knot spacing in seconds.
            t0: start time in seconds.
            order: spline order (4 for cubic).

        Returns:
            The spline, with ``control_tangent`` zero and ``reference_poses`` equal to ``poses``.

        Raises:
            ShapeError: on a wrong shape, an order below 2 or fewer than ``order`` poses.
        """
        return cls(poses, dt, t0, order)

    @property
    def batch_shape(self) -> torch.Size:
        """Leading dims of the control poses."""
        return self.control_tangent.shape[:-2]

    @contextlib.contextmanager
    def out_of_range_sequences(self) -> Iterator[torch.Tensor]:
        """Within the block, a time outside the range (or past its sequence's
        :attr:`sequence_segments`) raises no :class:`~torchspline.errors.TimeRangeError`: the
        evaluation goes on with the time clamped into the range, and the yielded bool tensor of shape
        :attr:`batch_shape` (on the CPU) marks, once the block ends, each sequence
        that asked for one (all of them for a query shared by the batch). The solvers' costs use it,
        so that one sequence's step past the end of its spline rejects that sequence's step only.

        Example:
            >>> spline = SE3Spline.from_poses(torch.eye(4, dtype=torch.float64).repeat(2, 6, 1, 1), dt=0.1)
            >>> t = torch.tensor([[0.1, 0.2], [0.1, 0.9]], dtype=torch.float64)  # the second past 0.3 s
            >>> with spline.out_of_range_sequences() as outside:
            ...     _ = spline.evaluate(t)
            >>> outside.tolist()
            [False, True]
        """
        flags = torch.zeros(self.batch_shape, dtype=torch.bool, device="cpu")
        saved, self._out_of_range = self._out_of_range, flags
        try:
            yield flags
        finally:
            self._out_of_range = saved

    @staticmethod
    def apply_increments(tangent: torch.Tensor, reference: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rotation ``(..., 3, 3)`` and position ``(..., 3)`` of control poses from left increments
        ``tangent`` ``(..., 6)`` on ``reference`` poses ``(..., 4, 4)``."""
        raise NotImplementedError

    @classmethod
    def relative_tangents(cls, rotation: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        """The per-segment-step vectors ``(..., K - 1, 6)`` the product formula blends, from control
        rotations ``(..., K, 3, 3)`` and positions ``(..., K, 3)``: :meth:`pair_tangents` of neighbours."""
        return cls.pair_tangents(rotation[..., :-1, :, :], position[..., :-1, :], rotation[..., 1:, :, :], position[..., 1:, :])

    def _control_parts(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.apply_increments(self.control_tangent, self.reference_poses)

    def control_poses(self) -> torch.Tensor:
        """The control poses, shape ``(..., K, 4, 4)``, differentiable in ``control_tangent``."""
        return pose_from_parts(*self._control_parts())

    @torch.no_grad()
    def recenter_(self) -> None:
        """Fold ``control_tangent`` into ``reference_poses`` and zero it; the trajectory is unchanged.

        Call between solver steps (the optimiser's state refers to the old increments, so restart it).
        """
        self.reference_poses.copy_(self.control_poses())
        self.control_tangent.zero_()

    def evaluate(self, t: torch.Tensor | list[float], derivatives: int = 2) -> SplineEvaluation:
        """Pose and, as asked, its time derivatives at times ``t``.

        Args:
            t: query times, shape ``(M,)`` or ``(..., M)`` broadcasting against the batch shape;
                float64 seconds or int64 nanoseconds, within :attr:`time_range`.
            derivatives: 0 (pose only), 1 (and velocities) or 2 (and accelerations).

        Returns:
            A :class:`SplineEvaluation` with shapes ``(..., M, 4, 4)`` and ``(..., M, 3)``.

        Raises:
            TimeRangeError: a time outside :attr:`time_range`.
            ShapeError: a bad shape or dtype of ``t``, or ``derivatives`` not in {0, 1, 2}.
        """
        _check_derivatives(derivatives)
        x = self.normalised_time(t)
        rotation_k, position_k = self._control_parts()
        relative_k = self.relative_tangents(rotation_k, position_k)
        arguments = (x.to(rotation_k.device), rotation_k, position_k, relative_k, blending_rows(self.order, True), self.dt, derivatives)
        outputs = None
        if self.kernel_kind == "se3" and not _compiled_active():  # compiled_kernels() keep their loop
            outputs = _native.se3_evaluate(*arguments)  # None where the C loop does not apply
        if outputs is None:
            outputs = _kernel("lie")(self.kernel_kind, *arguments)
        return SplineEvaluation(*outputs)

    def evaluate_local(
        self, t: torch.Tensor, local_tangent: torch.Tensor, derivatives: int = 2, linearisation: RelativeLinearisation | None = None
    ) -> tuple[SplineEvaluation, torch.Tensor]:
        """Evaluate with each query's own ``order`` control poses perturbed by ``local_tangent``, to first order.

        Query ``i`` in segment ``s_i`` sees control poses ``exp(local_tangent[j]) T_{s_i + j}``,
        ``j = 0 … order - 1``, expanded to first order in ``local_tangent``: the value at
        ``local_tangent = 0`` is :meth:`evaluate`'s and the first derivatives there are exact, which is
        what linearisation needs. Because every query depends only on its own segment's poses,
        ``torch.func.jacfwd`` with respect to ``local_tangent`` at zero yields each residual's Jacobian
        with respect to the control poses it touches (zero elsewhere): the blocks of the banded
        Gauss-Newton matrix.

        The first-order form is what makes this cheap: the relative vectors the product formula blends
        (``log(T_{k-1}^-1 T_k)``) and their 6x6 Jacobians with respect to both poses are computed once per
        knot, and each query only gathers them and applies two 6x6 matrices, instead of a logarithm per
        query and tangent direction (measured: EuRoC imu_april's calibration went from 116-121 s to
        58 s, docs/benchmarks.md). The solvers now take the same derivatives from
        :meth:`SE3Spline.local_jacobians` (closed form, no forward mode through the kernel); this
        serves the unrolled solver, the split spline's reverse-mode linearisation and the pose-spline fit.

        Args:
            t: query times, ``(M,)`` or ``(..., M)``, as for :meth:`evaluate`.
            local_tangent: ``(order, 6)`` left increments, or ``(..., M, order, 6)`` per query.
            derivatives: 0, 1 or 2.
            linearisation: :meth:`relative_linearisation` of the current control poses, when several
                calls share it (a solver's linearisation of several terms); computed here otherwise.

        Returns:
            The evaluation (shapes as :meth:`evaluate`) and each query's segment index, int64 ``(..., M)``.
        """
        _check_derivatives(derivatives)
        check_shape(local_tangent, "local_tangent", ("...", self.order, 6))
        x = self.normalised_time(t)
        rotation_k, position_k = self._control_parts()
        x = x.to(rotation_k.device)
        segment, u = _kernels.locate(x, self.num_segments)
        if linearisation is None:
            linearisation = self._relative_jacobians(rotation_k, position_k)
        relative_k, jacobian_prev, jacobian_next = linearisation
        rotation = _kernels.gather(rotation_k, segment, 2)  # (..., M, 3, 3)
        position = _kernels.gather(position_k, segment, 1)
        rotation, position = self.first_order_increment(local_tangent[..., 0, :], rotation, position)
        relative = []
        for j in range(self.order - 1):
            step = _kernels.gather(relative_k, segment + j, 1)
            step = step + (_kernels.gather(jacobian_prev, segment + j, 2) @ local_tangent[..., j, :].unsqueeze(-1)).squeeze(-1)
            step = step + (_kernels.gather(jacobian_next, segment + j, 2) @ local_tangent[..., j + 1, :].unsqueeze(-1)).squeeze(-1)
            relative.append(step)
        # The kernel evaluates each query as a one-segment spline: its first control pose and relative vectors.
        order_dims = (*rotation.shape[:-2], self.order)
        outputs = _kernel("lie")(
            self.kernel_kind,
            u.unsqueeze(-1),
            rotation.unsqueeze(-3).expand(*order_dims, 3, 3),
            position.unsqueeze(-2).expand(*order_dims, 3),
            torch.stack(relative, -2),
            blending_rows(self.order, True),
            self.dt,
            derivatives,
        )
        # One query per local "spline": drop that unit query dim.
        pose, *derivative_outputs = outputs
        return SplineEvaluation(pose.squeeze(-3), *(None if o is None else o.squeeze(-2) for o in derivative_outputs)), segment

    def relative_linearisation(self) -> RelativeLinearisation:
        """The relative vectors of the control poses and their Jacobians, for :meth:`evaluate_local`."""
        return self._relative_jacobians(*self._control_parts())

    def _relative_jacobians(self, rotation_k: torch.Tensor, position_k: torch.Tensor) -> RelativeLinearisation:
        """The relative vectors ``(..., K - 1, 6)`` and their Jacobians ``(..., K - 1, 6, 6)`` with respect to
        left increments of the earlier and of the later control pose, every knot at once, in closed form
        (:meth:`pair_jacobian_later`; differentiable when the control poses are, and inside ``torch.func``
        transforms). The increments enter ``T_a^-1 T_b`` as ``T_a^-1 exp(-delta_a) exp(delta_b) T_b``, so
        the earlier pose's Jacobian is the later one's negated.

        Reverse mode through :meth:`pair_tangents` gave the same numbers (tests/test_spline.py compares
        them with forward mode) and took 9.2 ms for 200 knots and 20 ms for 8 x 200 on the 2-core CI VM,
        against 2.0-2.6 and 6-8 ms for the closed form (medians of 30, 2026-12-21).
        """
        rotation_b, position_b = rotation_k[..., 1:, :, :], position_k[..., 1:, :]
        relative = self.relative_tangents(rotation_k, position_k)
        jacobian_later = self.pair_jacobian_later(relative, rotation_b, position_b)
        return RelativeLinearisation(relative, -jacobian_later, jacobian_later)

    @staticmethod
    def first_order_increment(tangent: torch.Tensor, rotation: torch.Tensor, position: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`apply_increments` to first order in ``tangent`` ``(..., 6)`` on rotation ``(..., 3, 3)``
        and position ``(..., 3)``: exact value and derivative at zero."""
        raise NotImplementedError

    @staticmethod
    def pair_tangents(
        rotation_a: torch.Tensor, position_a: torch.Tensor, rotation_b: torch.Tensor, position_b: torch.Tensor
    ) -> torch.Tensor:
        """The vector ``(..., 6)`` the product formula blends between consecutive control poses a and b."""
        raise NotImplementedError

    @staticmethod
    def pair_jacobian_later(relative: torch.Tensor, rotation_b: torch.Tensor, position_b: torch.Tensor) -> torch.Tensor:
        """The derivative ``(..., 6, 6)`` of :meth:`pair_tangents` ``relative`` ``(..., 6)`` with respect to a
        left increment (:meth:`apply_increments`) of pose b (rotation ``(..., 3, 3)``, position ``(..., 3)``)."""
        raise NotImplementedError

    def forward(self, t: torch.Tensor, derivatives: int = 2) -> SplineEvaluation:
        """Same as :meth:`evaluate`."""
        return self.evaluate(t, derivatives)


class SE3Spline(_LieSpline):
    r"""Cumulative B-spline on SE(3) (Spline Fusion eq. 3-5), any order >= 2.

    Args:
        reference_poses: reference control poses ``T_world_body``, shape ``(..., K, 4, 4)``, K >= order.
        dt: knot spacing in seconds.
        t0: start time in seconds.
        order: spline order (4 for cubic).

    Example:
        >>> from torchspline.lie import exp_se3
        >>> poses = exp_se3(0.1 * torch.arange(36, dtype=torch.float64).reshape(6, 6).sin())
        >>> spline = SE3Spline.from_poses(poses, dt=0.1)
        >>> spline.time_range
        (0.0, 0.30000000000000004)
        >>> out = spline.evaluate(torch.tensor([0.0, 0.15, 0.3], dtype=torch.float64))
        >>> out.pose.shape, out.acceleration_world.shape
        (torch.Size([3, 4, 4]), torch.Size([3, 3]))
    """

    kernel_kind = "se3"

    @staticmethod
    def apply_increments(tangent: torch.Tensor, reference: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``exp(tangent) reference`` as rotation and position (:func:`~torchspline.lie.left_perturb_parts`)."""
        return left_perturb_parts(tangent, reference)

    def _control_parts(self) -> tuple[torch.Tensor, torch.Tensor]:
        # The C loop where it applies (float64 on the CPU, no graph): in a batched mocap fit every spline
        # evaluation starts here, 8 x 203 knots in 1.5 ms eager (docs/benchmarks.md, "Control poses in C").
        native = _native.se3_control(self.control_tangent, self.reference_poses)
        return native if native is not None else super()._control_parts()

    @classmethod
    def relative_tangents(cls, rotation: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        native = _native.se3_relative(rotation, position)
        return native if native is not None else super().relative_tangents(rotation, position)

    def _relative_jacobians(self, rotation_k: torch.Tensor, position_k: torch.Tensor) -> RelativeLinearisation:
        native = _native.se3_relative_linearisation(rotation_k, position_k)
        if native is None:
            return super()._relative_jacobians(rotation_k, position_k)
        relative, later = native
        return RelativeLinearisation(relative, -later, later)

    @staticmethod
    def first_order_increment(tangent: torch.Tensor, rotation: torch.Tensor, position: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # exp([v, w]) T = (I + [[w^, v], [0, 0]]) T + O(|tangent|^2).
        v, w = tangent[..., :3], tangent[..., 3:]
        return rotation + _hat_times(w, rotation), position + cross3(w, position) + v

    @staticmethod
    def pair_tangents(
        rotation_a: torch.Tensor, position_a: torch.Tensor, rotation_b: torch.Tensor, position_b: torch.Tensor
    ) -> torch.Tensor:
        # log(T_a^-1 T_b): R = R_a^T R_b, t = R_a^T (p_b - p_a).
        return log_se3_parts(matmul3(rotation_a.mT, rotation_b), mat_t_vec(rotation_a, position_b - position_a))

    @staticmethod
    def pair_jacobian_later(relative: torch.Tensor, rotation_b: torch.Tensor, position_b: torch.Tensor) -> torch.Tensor:
        # T_a^-1 exp(delta) T_b = exp(relative) exp(Ad(T_b^-1) delta): J_r^-1(relative) Ad(T_b^-1).
        rotation_t = rotation_b.mT
        return right_jacobian_inverse_se3(relative) @ adjoint_se3_parts(rotation_t, -mat_t_vec(rotation_b, position_b))

    def local_jacobians(
        self, t: torch.Tensor, derivatives: int = 2, linearisation: RelativeLinearisation | None = None, defer: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | _native.DeferredJacobians, torch.Tensor]:
        """The evaluation at ``t`` with its first derivatives, in closed form, for linearisation.

        The derivatives are those of :meth:`evaluate_local` with respect to its per-query increments
        (the ``order`` left increments of the control poses each query reads) and with respect to the
        query times; :func:`torchspline._local_jacobians.se3_local_jacobians` has the layout.

        Args:
            t: query times, ``(M,)`` or ``(..., M)``, as for :meth:`evaluate`.
            derivatives: 0, 1 or 2.
            linearisation: :meth:`relative_linearisation`, when several calls share it.
            defer: where the C loop applies, leave ``d_local`` uncomputed, a
                :class:`~torchspline._native.DeferredJacobians` for the solvers' C sums.

        Returns:
            ``(segment, rotation (*Q, 3, 3), value (*Q, n), d_local (*Q, n, 6 order), d_time (*Q, n))``, ``Q``
            the spline's batch dims and ``t``'s broadcast; ``segment`` (each query's first control pose)
            has ``t``'s shape, shared by the batch where ``t`` is unbatched.
        """
        _check_derivatives(derivatives)
        x = self.normalised_time(t)
        rotation_k, position_k = self._control_parts()
        segment, u = _kernels.locate(x.to(rotation_k.device), self.num_segments)
        if linearisation is None:
            linearisation = self._relative_jacobians(rotation_k, position_k)
        u = u.to(rotation_k.dtype)
        rows = blending_rows(self.order, True)
        basis = [[b * (1.0 / self.dt**k) for b in basis_polynomials(u, rows, k)] for k in range(4)]
        # The C loop where it applies (float64 on the CPU, no graph): the same numbers, 5-10x faster.
        native = _native.se3_local_jacobians(segment, basis, rotation_k, position_k, linearisation, derivatives, defer)
        if native is not None:
            return (segment, *native)
        relative_k, jacobian_prev, jacobian_next = linearisation
        steps = range(self.order - 1)
        relative = torch.stack([_kernels.gather(relative_k, segment + j, 1) for j in steps], -2)
        earlier = torch.stack([_kernels.gather(jacobian_prev, segment + j, 2) for j in steps], -3)
        later = torch.stack([_kernels.gather(jacobian_next, segment + j, 2) for j in steps], -3)
        outputs = se3_local_jacobians(
            _kernels.gather(rotation_k, segment, 2), _kernels.gather(position_k, segment, 1), relative, earlier, later, *basis, derivatives
        )
        return (segment, *outputs)


class SplitSpline(_LieSpline):
    r"""Cumulative B-spline on SO(3) with an ordinary B-spline on R³ for the position, any order >= 2.

    This is basalt's ``Se3Spline``: rotation :math:`R(u) = R_s \prod_j \exp(\tilde B_j(u) \log(R_{s+j-1}^\top
    R_{s+j}))` and position :math:`p(u) = \sum_j B_j(u) p_{s+j}`.

    Args:
        reference_poses: reference control poses ``T_world_body``, shape ``(..., K, 4, 4)``, K >= order.
        dt: knot spacing in seconds.
        t0: start time in seconds.
        order: spline order (4 for cubic).

    Example:
        >>> poses = torch.eye(4, dtype=torch.float64).repeat(5, 1, 1)
        >>> out = SplitSpline.from_poses(poses, dt=0.5).evaluate(torch.tensor([0.25], dtype=torch.float64))
        >>> out.angular_velocity_body.detach()
        tensor([[0., 0., 0.]], dtype=torch.float64)
    """

    kernel_kind = "split"

    @staticmethod
    def apply_increments(tangent: torch.Tensor, reference: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(exp(tangent_w) R_ref, p_ref + tangent_v)``."""
        return matmul3(exp_so3(tangent[..., 3:]), reference[..., :3, :3]), reference[..., :3, 3] + tangent[..., :3]

    @staticmethod
    def first_order_increment(tangent: torch.Tensor, rotation: torch.Tensor, position: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return rotation + _hat_times(tangent[..., 3:], rotation), position + tangent[..., :3]

    @staticmethod
    def pair_tangents(
        rotation_a: torch.Tensor, position_a: torch.Tensor, rotation_b: torch.Tensor, position_b: torch.Tensor
    ) -> torch.Tensor:
        return torch.cat([position_b - position_a, log_so3(matmul3(rotation_a.mT, rotation_b))], dim=-1)

    @staticmethod
    def pair_jacobian_later(relative: torch.Tensor, rotation_b: torch.Tensor, position_b: torch.Tensor) -> torch.Tensor:
        # The position difference moves by the increment's translation; R_a^T exp(w) R_b is
        # exp(relative_w) exp(R_b^T w): J_r^-1(relative_w) R_b^T.
        eye = torch.eye(3, dtype=relative.dtype, device=relative.device).expand_as(rotation_b)
        zeros = torch.zeros_like(rotation_b)
        rotation = right_jacobian_inverse_so3(relative[..., 3:]) @ rotation_b.mT
        return torch.cat([torch.cat([eye, zeros], -1), torch.cat([zeros, rotation], -1)], -2)


class RdSpline(_UniformSpline):
    r"""Uniform B-spline in :math:`\mathbb{R}^D` (biases and other vector signals), any order >= 2.

    .. math:: x(u) = \sum_{j=0}^{N-1} B_j(u)\, c_{s+j}

    Args:
        control_points: shape ``(..., K, D)``, K >= order; held as the parameter ``control_points``.
        dt: knot spacing in seconds.
        t0: start time in seconds.
        order: spline order (4 for cubic).

    Example:
        >>> spline = RdSpline(torch.arange(5.0, dtype=torch.float64).unsqueeze(-1), dt=1.0)
        >>> spline.evaluate(torch.tensor([0.0, 1.0], dtype=torch.float64)).value.detach()
        tensor([[1.],
                [2.]], dtype=torch.float64)
    """

    def __init__(self, control_points: torch.Tensor, dt: float, t0: float = 0.0, order: int = 4) -> None:
        sizes = check_shape(control_points, "control_points", ("...", "K", "D"))
        super().__init__(sizes["K"], dt, t0, order)
        self.control_points = nn.Parameter(control_points.detach().clone())

    def evaluate(self, t: torch.Tensor | list[float], derivatives: int = 0) -> RdEvaluation:
        """Value and, as asked, time derivatives at times ``t``.

        Args:
            t: query times, shape ``(M,)`` or ``(..., M)``; float64 seconds or int64 nanoseconds.
            derivatives: 0, 1 or 2.

        Returns:
            An :class:`RdEvaluation` of ``(..., M, D)`` tensors.

        Raises:
            TimeRangeError: a time outside :attr:`time_range`.
        """
        _check_derivatives(derivatives)
        x = self.normalised_time(t).to(self.control_points.device)
        rows = blending_rows(self.order, False)
        return RdEvaluation(*_kernel("rd")(x, self.control_points, rows, self.dt, derivatives))

    def basis_weights(self, t: torch.Tensor | list[float], derivative: int = 0) -> torch.Tensor:
        """The weights ``w`` ``(..., M, K)`` with ``value = w @ control_points`` at times ``t`` (as for
        :meth:`evaluate`), or with ``derivative`` 1 or 2 its first or second time derivative (per
        second, per second squared): each row holds the ``order`` basis values of its segment, zeros
        elsewhere. They are the derivatives in the control points, which do not depend on them (the
        kernel run on the identity as control points, so they are its numbers exactly).

        Example:
            >>> spline = RdSpline(torch.randn(6, 3, dtype=torch.float64), dt=0.5)
            >>> t = torch.tensor([0.1, 1.2], dtype=torch.float64)
            >>> bool(torch.allclose(spline.basis_weights(t) @ spline.control_points, spline.evaluate(t).value))
            True
            >>> rate = spline.evaluate(t, derivatives=1).first_derivative
            >>> bool(torch.allclose(spline.basis_weights(t, derivative=1) @ spline.control_points, rate))
            True
        """
        _check_derivatives(derivative)
        x = self.normalised_time(t).to(self.control_points.device)
        eye = torch.eye(self.num_knots, dtype=self.control_points.dtype, device=self.control_points.device)
        return _kernel("rd")(x, eye, blending_rows(self.order, False), self.dt, derivative)[derivative]

    def forward(self, t: torch.Tensor, derivatives: int = 0) -> RdEvaluation:
        """Same as :meth:`evaluate`."""
        return self.evaluate(t, derivatives)
