"""Argument validation: the single shape helper (docstring shapes and runtime checks use the same
notation), and the checks of positive numbers and increasing times built on it."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch

from .errors import ShapeError, TorchsplineError

__all__ = [
    "check_shape",
    "shape_str",
    "broadcast_shapes",
    "as_finite_float",
    "as_real_number",
    "check_positive",
    "check_non_negative",
    "check_increasing_seconds",
    "rigid_transform_problem",
]

Spec = Sequence[int | str]

# How far from orthonormal a rigid transform's rotation block may be where a model takes one: float64
# products of rotations stay within about 1e-15; float32 ones not (exp_se3 of 10,000 random float32 twists
# reached 1.0e-6 from orthonormal), so there the bound is 64 of the dtype's epsilons (7.6e-6).
RIGID_TOLERANCE = 1e-6
_LAST_ROW = (0.0, 0.0, 0.0, 1.0)


def shape_str(spec: Spec) -> str:
    """Write a shape spec the way docstrings do, e.g. ``(..., K, 4, 4)``."""
    inner = ", ".join(str(s) for s in spec)
    return f"({inner},)" if len(spec) == 1 else f"({inner})"


def broadcast_shapes(*shapes: Sequence[int]) -> torch.Size:
    """The shape that tensors of ``shapes`` broadcast to, by torch's rules (trailing dims aligned, a
    dim of 1 stretched), e.g. ``(8, 1)`` and ``(2000,)`` to ``(8, 2000)``.

    What ``torch.broadcast_shapes`` returns, in plain Python: its first call in a process imports
    ``torch.fx.experimental.symbolic_shapes`` and sympy (0.5 s), and each call takes 39 us against
    about 1 us here (2-core CI VM, torch 2.13, 2026-12-24); the solvers call it hundreds of times a fit.

    Raises:
        ShapeError: dims that differ and are not 1.
    """
    ndim = 0
    for shape in shapes:  # a loop, not max() of a generator, which torch.compile cannot trace
        ndim = max(ndim, len(shape))
    out = [1] * ndim
    for shape in shapes:
        for i, size in enumerate(shape, ndim - len(shape)):
            if size != 1:
                if out[i] != 1 and out[i] != size:
                    raise ShapeError(f"expected shapes that broadcast together, got {', '.join(shape_str(tuple(s)) for s in shapes)}")
                out[i] = size
    return torch.Size(out)


def check_shape(
    tensor: torch.Tensor,
    name: str,
    spec: Spec,
    *,
    minimum: dict[str, int] | None = None,
    sizes: dict[str, int] | None = None,
    floating: bool = True,
) -> dict[str, int]:
    """Check ``tensor`` against a shape spec and return the sizes of its named dims.

    Args:
        tensor: the tensor to check.
        name: the argument's name, used in the message.
        spec: the expected shape; ``"..."`` as the first entry admits any leading dims, strings name
            dims whose sizes are returned, ints are fixed sizes.
        minimum: lower bounds of named dims, e.g. ``{"K": 4}``.
        sizes: named dims whose sizes are already known (from another argument).
        floating: require a floating-point dtype.

    Returns:
        The size of every named dim, merged with ``sizes``.

    Raises:
        ShapeError: when the shape, a size bound or the dtype does not match.

    Example:
        >>> check_shape(torch.zeros(2, 5, 4, 4), "poses", ("...", "K", 4, 4))
        {'K': 5}
    """
    if not isinstance(tensor, torch.Tensor):
        raise ShapeError(f"{name} must be a torch.Tensor of shape {shape_str(spec)}, got {type(tensor).__name__}")
    given = dict(sizes or {})
    known = dict(given)
    has_batch = len(spec) > 0 and spec[0] == "..."
    fixed = list(spec[1:] if has_batch else spec)
    shape = tuple(tensor.shape)

    def fail(extra: str = "") -> ShapeError:
        expected = shape_str(spec)
        if given:
            expected += " with " + ", ".join(f"{k} = {v}" for k, v in given.items())
        return ShapeError(f"{name} must have shape {expected}{extra}, got {shape_str(shape)}")

    if len(shape) < len(fixed) or (not has_batch and len(shape) != len(fixed)):
        raise fail()
    tail = shape[len(shape) - len(fixed) :]
    for want, got in zip(fixed, tail):
        if isinstance(want, int):
            if want != got:
                raise fail()
        else:
            if want in known and known[want] != got:
                raise fail()
            known[want] = got
    for dim, low in (minimum or {}).items():
        if known.get(dim, low) < low:
            raise fail(f" and {dim} >= {low}")
    if floating and not tensor.is_floating_point():
        raise ShapeError(f"{name} must be a floating-point tensor, got dtype {tensor.dtype}")
    return {k: v for k, v in known.items() if k in {s for s in fixed if isinstance(s, str)} or k in (sizes or {})}


def as_finite_float(value: object) -> float:
    """``value`` (a number, numpy scalar or one-element tensor) as a Python float; NaN for a bool or
    anything not convertible (an integer too large for a float included), so that one finiteness test
    refuses all."""
    if isinstance(value, bool):
        return math.nan
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, RuntimeError, OverflowError):
        return math.nan


def as_real_number(value: object) -> float:
    """``value`` as a Python float where it is a real number: a :class:`numbers.Real` (numpy's scalars
    included) or a 0-d integer or floating-point tensor or array; NaN for anything else (a bool, a
    string, a tensor of more dims, a complex number, an integer too large for a float), so that one
    finiteness test refuses all."""
    if isinstance(value, torch.Tensor):
        real = value.ndim == 0 and value.dtype != torch.bool and not value.is_complex()
    elif isinstance(value, numbers.Real):
        real = not isinstance(value, bool)
    else:  # a numpy array, without importing numpy: 0-d, of a signed, unsigned or floating dtype
        real = getattr(value, "ndim", None) == 0 and getattr(getattr(value, "dtype", None), "kind", None) in ("i", "u", "f")
    if not real:
        return math.nan
    try:
        return float(value)  # type: ignore[arg-type]
    except OverflowError:
        return math.nan


def check_positive(value: object, name: str, unit: str, error: type[TorchsplineError]) -> float:
    """``value`` as a positive, finite Python float, else ``error`` naming ``name`` and ``unit`` (e.g.
    ``" of seconds"``); a bool is refused."""
    number = as_finite_float(value)
    if not math.isfinite(number) or number <= 0:
        raise error(f"{name} must be a positive number{unit}, got {value!r}")
    return number


def check_non_negative(value: object, name: str, unit: str, error: type[TorchsplineError]) -> float:
    """``value`` as a finite Python float of at least 0 (a noise's sigma, where 0 is none), else
    ``error`` naming ``name`` and ``unit`` (e.g. ``" of pixels"``); a bool is refused."""
    number = as_finite_float(value)
    if not math.isfinite(number) or number < 0:
        raise error(f"{name} must be a finite non-negative number{unit}, got {value!r}")
    return number


def check_count(value: object, name: str, minimum: int, error: type[TorchsplineError]) -> int:
    """``value`` (an int, or an integer such as numpy's) as an int of at least ``minimum``, else ``error``
    naming ``name``; a bool is refused."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise error(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def check_increasing_seconds(t: torch.Tensor, name: str, minimum: int, error: type[TorchsplineError]) -> int:
    """The count of times ``t`` ``(M,)``, float64 seconds, at least ``minimum`` of them: a
    :class:`~torchspline.errors.ShapeError` for the shape or dtype, ``error`` unless finite and strictly
    increasing."""
    count = check_shape(t, name, ("M",), minimum={"M": minimum})["M"]
    if t.dtype != torch.float64:
        raise ShapeError(f"{name} must be float64 seconds, got dtype {t.dtype}")
    if not bool(torch.isfinite(t).all()) or not bool((t[1:] > t[:-1]).all()):
        raise error(f"{name} must be finite and strictly increasing, got {t.tolist()[:8]}...")
    return count


def rigid_transform_problem(matrix: torch.Tensor, tolerance: float | None = None) -> str | None:
    """Why ``matrix`` ``(..., 4, 4)`` is not a batch of rigid transforms, as the rest of a message after
    the matrix's name ("must ..., got ..."; the first offending matrix's values), or None where it is
    one: entries finite, the last row ``[0, 0, 0, 1]`` (within 1e-9) and the rotation block orthonormal
    within ``tolerance`` (the largest entry of ``|R^T R - I|``; None: :data:`RIGID_TOLERANCE`, or 64
    epsilons of a coarser dtype) with determinant +1.

    Example:
        >>> rigid_transform_problem(2.0 * torch.eye(4, dtype=torch.float64))
        'must have the last row [0, 0, 0, 1], got [0.0, 0.0, 0.0, 2.0]'
    """
    if tolerance is None:
        tolerance = max(RIGID_TOLERANCE, 64 * torch.finfo(matrix.dtype).eps)
    values = matrix.detach().to(torch.float64).reshape(-1, 4, 4)
    finite = torch.isfinite(values).flatten(-2).all(-1)
    if not bool(finite.all()):
        return f"must have finite entries, got {values[~finite][0].tolist()}"
    last = (values[:, 3] - values.new_tensor(_LAST_ROW)).abs().amax(-1) > 1e-9
    if bool(last.any()):
        return f"must have the last row [0, 0, 0, 1], got {values[last][0, 3].tolist()}"
    rotation = values[:, :3, :3]
    deviation = (rotation.mT @ rotation - torch.eye(3, dtype=torch.float64, device=values.device)).abs().amax((-2, -1))
    determinant = torch.linalg.det(rotation)
    bad = (deviation > tolerance) | (determinant <= 0)
    if bool(bad.any()):
        i = int(bad.nonzero()[0, 0])
        return (
            f"must have a rotation block (orthonormal within {tolerance:g}, determinant +1), got "
            f"|R^T R - I| = {float(deviation[i]):.3g} and det(R) = {float(determinant[i]):.6g}"
        )
    return None
