r"""Gradients through a spline solve: the implicit function theorem at the optimum, or unrolled steps.

The *unknowns* :math:`\theta` are what :func:`~torchspline.solvers.levenberg_marquardt` steps on: the
spline's ``control_tangent`` (left increments on its reference poses, zero after a solve) and the
globals. The *inputs* :math:`\phi` are whatever else the terms read that requires grad: measurements,
noise weights, a network's outputs, tensors the term closures capture or buffers of the objective.

Implicit differentiation. At a minimum of :math:`C(\theta, \phi) = \tfrac12 \sum r^2` the gradient
:math:`g = \partial C / \partial \theta` vanishes, so

.. math:: \frac{d\theta^*}{d\phi} = -H^{-1} \frac{\partial g}{\partial \phi}, \qquad H = \frac{\partial^2 C}{\partial \theta^2}.

:func:`implicit_parameters` returns :math:`\theta^* + c` where :math:`c` is zero in value and, in the
backward pass, maps an incoming gradient :math:`v` to :math:`-H^{-1} v` attached to :math:`g(\theta^*, \phi)`
(built with ``create_graph``): autograd then gives :math:`-(H^{-1} v)^\top \partial g / \partial \phi`,
the theorem's vector-Jacobian product, for every input at once and for nothing more than one solve
per backward pass. ``hessian="exact"`` solves with conjugate gradients on Hessian-vector products
(double backward through the cost) preconditioned by the Gauss-Newton matrix's banded factorisation,
the solver's own; ``"gauss-newton"`` uses that factorisation alone: exact for zero residuals, an
error of the order of residual × curvature otherwise. The gradient is only as good as the optimum:
solve to a tight tolerance first.

Unrolled differentiation. :func:`unrolled_gauss_newton` takes a fixed number of damped Gauss-Newton
steps inside autograd, from the current state: the gradient of what those steps produce, including
with respect to the starting values given as ``initial``. Memory grows with the steps.

Both return a :class:`~torchspline.solvers.SolverResult` whose ``parameters`` hold the solution as
tensors keyed by the objective's names; evaluate anything with them through
:func:`call_with_parameters` (``torch.func.functional_call``). Batched problems work as in the solver:
sequences stay independent (conjugate gradients runs per sequence). The unrolled steps take every
sequence alike: one whose residuals are not finite is refused, naming it.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Mapping, Sequence

import torch
from torch import nn

from ..camera import second_derivatives
from ..errors import ShapeError, TorchsplineError
from ..lie import pose_from_parts
from ..spline import SE3Spline, SplitSpline
from ._system import SolverResult, Term, _Bound, _cost, _global_parameters, _linearise, damped_system, marquardt_diagonal
from .banded import bordered_solve_ex

__all__ = ["implicit_parameters", "unrolled_gauss_newton", "call_with_parameters", "ImplicitGradientWarning"]

HESSIANS = ("exact", "gauss-newton")


def check_hessian(hessian: str) -> None:
    """A :class:`~torchspline.errors.ShapeError` unless ``hessian`` is one of :data:`HESSIANS`."""
    if hessian not in HESSIANS:
        raise ShapeError(f"hessian must be one of {HESSIANS}, got {hessian!r}")


class ImplicitGradientWarning(UserWarning):
    """An implicit gradient computed from an unconverged linear solve: approximate."""


class _Call(nn.Module):
    def __init__(self, objective: nn.Module, fn: Callable) -> None:
        super().__init__()
        self.objective = objective
        self.fn = fn

    def forward(self, *args, **kwargs):
        return self.fn(self.objective, *args, **kwargs)


def call_with_parameters(objective: nn.Module, parameters: Mapping[str, torch.Tensor], fn: Callable, *args, **kwargs):
    """``fn(objective, *args, **kwargs)`` with the objective's tensors named in ``parameters`` replaced.

    Args:
        objective: the module a solver ran on.
        parameters: tensors keyed by the objective's parameter and buffer names (a
            :class:`~torchspline.solvers.SolverResult`'s ``parameters``).
        fn: any function of the objective, e.g. ``lambda obj, t: obj.trajectory.evaluate(t, 0).pose``.

    Returns:
        What ``fn`` returns, differentiable in ``parameters``.

    Raises:
        ShapeError: a name in ``parameters`` that is none of the objective's parameters and buffers.

    Example:
        >>> spline = SE3Spline.from_poses(torch.eye(4, dtype=torch.float64).repeat(4, 1, 1), dt=1.0)
        >>> shifted = {"control_tangent": torch.tensor([1.0, 0, 0, 0, 0, 0], dtype=torch.float64).repeat(4, 1)}
        >>> call_with_parameters(spline, shifted, lambda s, t: s.evaluate(t, 0).pose[0, :3, 3], [0.5])
        tensor([1., 0., 0.], dtype=torch.float64)
    """
    known = {name for name, _ in objective.named_parameters()} | {name for name, _ in objective.named_buffers()}
    unknown = sorted(set(parameters) - known)
    if unknown:
        raise ShapeError(f"parameters must be named as the objective's parameters and buffers, got unknown names {unknown}")
    prefixed = {"objective." + name: value for name, value in parameters.items()}
    return torch.func.functional_call(_Call(objective, fn), prefixed, args, kwargs, strict=False)


def _unknowns(objective: nn.Module, spline: SE3Spline | SplitSpline) -> tuple[list[str], list[torch.Tensor]]:
    """Names (in ``objective``) and tensors of the solver's unknowns: the spline's tangent, then the globals."""
    globals_ = _global_parameters(objective, spline)
    tangent = [name for name, p in objective.named_parameters() if p is spline.control_tangent]
    if not tangent:
        raise ShapeError("the objective must contain the spline (its control_tangent is not among the objective's parameters)")
    return tangent + [n for n, _ in globals_], [spline.control_tangent] + [p for _, p in globals_]


def _batch_dot(a: Sequence[torch.Tensor], b: Sequence[torch.Tensor], nb: int) -> torch.Tensor:
    return sum((x * y).reshape(*x.shape[:nb], -1).sum(-1) for x, y in zip(a, b))  # type: ignore[return-value]


def _scaled(vectors: Sequence[torch.Tensor], scale: torch.Tensor, nb: int) -> list[torch.Tensor]:
    # Each vector keeps its unknown's dtype (a float32 problem's float64 time shift; a promoted vector
    # would not match its gradient in the Hessian-vector products).
    return [v * scale.to(v.dtype).reshape(tuple(scale.shape) + (1,) * (v.ndim - nb)) for v in vectors]


class _GaussNewtonSolve:
    """``(J^T J + ridge D)^{-1}`` on lists ``[tangent (*B, K, 6), global_1, ...]`` through the banded factorisation."""

    def __init__(self, objective, spline, terms, globals_, ridge: float) -> None:
        band, border, corner, _, _, sizes = _linearise(objective, spline, terms, globals_)
        self.nb = len(spline.batch_shape)
        self.shapes = [p.shape for _, p in globals_]
        self.dtypes = [p.dtype for _, p in globals_]
        self.sizes = sizes
        self.diag_b, self.diag_g = marquardt_diagonal(band, corner)
        self.band, self.corner = damped_system(band, corner, self.diag_b, self.diag_g, ridge)
        self.border = border
        self.ridge = ridge
        # The sequences whose matrix factorises (a sequence with a non-finite cost, which the solver
        # left alone, has none): the others' solutions are zero, their gradients cut, not the batch's.
        batch = tuple(spline.batch_shape)
        zero_b = band.band.new_zeros(*batch, spline.num_knots, 6)
        self.usable = bordered_solve_ex(self.band, border, self.corner, zero_b, zero_b.new_zeros(*batch, sum(sizes)))[2]

    def flat_globals(self, vectors: Sequence[torch.Tensor]) -> torch.Tensor:
        batch, dtype = vectors[0].shape[: self.nb], self.band.band.dtype
        if len(vectors) == 1:
            return vectors[0].new_zeros(*batch, 0, dtype=dtype)
        # In the system's dtype (the spline's): a float32 problem's time shift is float64.
        return torch.cat([v.reshape(*batch, -1).to(dtype) for v in vectors[1:]], -1)

    def split_globals(self, flat: torch.Tensor) -> list[torch.Tensor]:
        out, offset = [], 0
        for shape, dtype, n in zip(self.shapes, self.dtypes, self.sizes):
            out.append(flat[..., offset : offset + n].reshape(shape).to(dtype))
            offset += n
        return out

    def ridge_matvec(self, vectors: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """The ridge's contribution ``ridge D x``, added to exact Hessian-vector products."""
        flat = self.flat_globals(vectors) * self.diag_g * self.ridge
        return [vectors[0] * self.diag_b * self.ridge, *self.split_globals(flat)]

    def cut(self, vectors: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """``vectors`` with the sequences that are not :attr:`usable` zeroed."""
        shape = tuple(self.usable.shape)
        return [torch.where(self.usable.reshape(shape + (1,) * (v.ndim - self.nb)), v, torch.zeros_like(v)) for v in vectors]

    def __call__(self, vectors: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        x_b, x_g, _ = bordered_solve_ex(self.band, self.border, self.corner, vectors[0], self.flat_globals(vectors))
        return self.cut([x_b, *self.split_globals(x_g)])


def _conjugate_gradients(hvp, precondition, rhs, nb: int, max_iterations: int, tolerance: float) -> list[torch.Tensor]:
    """Solve ``H x = rhs`` per batch element by preconditioned conjugate gradients; a
    :class:`ImplicitGradientWarning` where a batch element's residual is still above ``tolerance``
    of its right-hand side after ``max_iterations``, or the curvature along a direction was not
    positive (not a minimum)."""
    x = [torch.zeros_like(v) for v in rhs]
    r = list(rhs)
    z = precondition(r)
    p = list(z)
    rz = _batch_dot(r, z, nb)
    target = tolerance * _batch_dot(rhs, rhs, nb).sqrt()
    indefinite = torch.zeros_like(rz, dtype=torch.bool)
    for _ in range(max_iterations):
        if bool((_batch_dot(r, r, nb).sqrt() <= target).all()):
            break
        hp = hvp(p)
        curvature = _batch_dot(p, hp, nb)
        indefinite |= (curvature <= 0) & (_batch_dot(r, r, nb).sqrt() > target)
        alpha = torch.where(curvature > 0, rz / curvature.where(curvature > 0, torch.ones_like(curvature)), torch.zeros_like(rz))
        x = [a + b for a, b in zip(x, _scaled(p, alpha, nb))]
        r = [a - b for a, b in zip(r, _scaled(hp, alpha, nb))]
        z = precondition(r)
        rz_next = _batch_dot(r, z, nb)
        beta = torch.where(rz > 0, rz_next / rz.where(rz > 0, torch.ones_like(rz)), torch.zeros_like(rz))
        p = [a + b for a, b in zip(z, _scaled(p, beta, nb))]
        rz = rz_next
    relative = _batch_dot(r, r, nb).sqrt() / _batch_dot(rhs, rhs, nb).sqrt().clamp_min(1e-300)
    if bool((relative > tolerance).any()) or bool(indefinite.any()):
        warnings.warn(
            f"implicit gradient: conjugate gradients left relative residuals up to {float(relative.max()):.1e} after "
            f"{max_iterations} iterations at most (tolerance {tolerance:.0e}; a direction of non-positive curvature in "
            f"{int(indefinite.sum())} of {indefinite.numel()} sequences): the gradient is approximate; is the fit at a minimum?",
            ImplicitGradientWarning,
            stacklevel=4,
        )
    return x


class _ImplicitCorrection(torch.autograd.Function):
    """Zero in value; maps the gradient ``v`` of the solution to ``-H^{-1} v`` on the cost gradient."""

    @staticmethod
    def forward(ctx, solve, *gradients):
        ctx.solve = solve
        return tuple(torch.zeros_like(g) for g in gradients)

    @staticmethod
    def backward(ctx, *incoming):
        if torch.is_grad_enabled():  # create_graph: -H^{-1} v's own dependence on the inputs is not built
            # (once_differentiable would not do: autograd.grad prunes its error node and goes on, wrong)
            raise RuntimeError(
                "implicit_parameters' gradients are first order: differentiate without create_graph=True "
                "(for second order, unroll the steps: solvers.unrolled_gauss_newton)"
            )
        solution = ctx.solve([torch.zeros_like(v) if v is None else v for v in incoming])
        return (None, *(-w for w in solution))


def default_ridge(dtype: torch.dtype) -> float:
    """:func:`implicit_parameters`' ridge unless one is given: 1e-9 of the diagonal, or 10 machine
    epsilons where that is below the dtype's precision. In float32, 1e-9 left a spline fitted to
    positions only (its rotations nearly free) without a positive definite matrix, and its gradient
    zero; 1.2e-6 gives 2.92609 against 2.92649 in float64 and 2.92638 by central differences."""
    return max(1e-9, 10.0 * torch.finfo(dtype).eps)


def implicit_parameters(
    objective: nn.Module,
    spline: SE3Spline | SplitSpline,
    terms: Sequence[Term],
    *,
    hessian: str = "exact",
    ridge: float | None = None,
    max_cg_iterations: int = 100,
    cg_tolerance: float = 1e-10,
) -> dict[str, torch.Tensor]:
    """The solution at the current state as tensors differentiable in the terms' inputs (module docstring).

    Call at an optimum of ``terms`` (after :func:`~torchspline.solvers.levenberg_marquardt`, or use its
    ``differentiable=True``); the spline must be recentred (``control_tangent`` zero).

    Args:
        objective: the module holding the spline and the globals.
        spline: the trajectory.
        terms: the residual terms the solution minimises.
        hessian: "exact" (conjugate gradients on Hessian-vector products, Gauss-Newton preconditioned)
            or "gauss-newton" (the Gauss-Newton matrix only).
        ridge: added to the Hessian relative to its diagonal, so that directions no residual constrains
            (padding, gauge) have finite gradients; None: :func:`default_ridge` of the spline's dtype.
        max_cg_iterations: conjugate-gradient iterations at most per backward pass.
        cg_tolerance: stop when the residual norm is below this fraction of the incoming gradient's.

    Returns:
        ``{name: tensor}`` for the spline's ``control_tangent`` and every global, values equal to the
        current ones, gradients by the implicit function theorem (first order: the backward pass
        itself is not differentiable); and a copy of the spline's ``reference_poses``, which the
        tangent is relative to.

    Warns:
        ImplicitGradientWarning: in a backward pass, where conjugate gradients did not reach
            ``cg_tolerance`` (a fit short of its minimum, or ``max_cg_iterations`` too few); where
            sequences have no positive definite Gauss-Newton matrix (times outside their spline, which
            are clamped as the solver clamps them, or weak directions): their gradients are zero; or
            where their cost gradient is not finite (NaN measurements or weights): their solutions
            are cut too, but their NaN reaches every input they read, inputs the batch shares too.

    Raises:
        ShapeError: an unknown ``hessian``, or an objective without the spline.
    """
    check_hessian(hessian)
    ridge = default_ridge(spline.control_tangent.dtype) if ridge is None else ridge
    names, tensors = _unknowns(objective, spline)
    globals_ = _global_parameters(objective, spline)
    nb = len(spline.batch_shape)
    leaves = [t.detach().clone().requires_grad_(True) for t in tensors]
    # The graph reads a copy of the spline's reference poses, which the objective's next solve moves
    # in place (recenter_), and the copy is returned with the solution: a backward pass, or
    # call_with_parameters, may come after the objective has moved on.
    reference_name = names[0].removesuffix("control_tangent") + "reference_poses"
    reference = spline.reference_poses.detach().clone()
    # The exact Hessian differentiates the gradient again: a fixed camera's projection must keep its
    # curvature (camera.second_derivatives), which its fast first-order path drops.
    exact = contextlib.nullcontext() if hessian == "gauss-newton" else second_derivatives()
    # Times clamped, not refused, as in the solver: a sequence whose times leave its spline (its initial
    # cost was not finite, and the solver left it alone) is cut below, not the batch's backward pass.
    with torch.enable_grad(), exact, spline.out_of_range_sequences() as outside:
        bound = [_Bound(objective, term) for term in terms]
        swapped = {"objective." + n: leaf for n, leaf in zip(names, leaves)} | {"objective." + reference_name: reference}
        cost = 0.5 * sum(torch.func.functional_call(b, swapped, (spline,), strict=False).square().sum() for b in bound)
        # A global that no term reads has a zero gradient, without a graph (nothing flows to it).
        gradients = torch.autograd.grad(cost, leaves, create_graph=True, allow_unused=True, materialize_grads=True)
        # Linearised now, at the solution, for the same reason.
        gauss_newton = _GaussNewtonSolve(objective, spline, terms, globals_, ridge)
    gauss_newton.usable = gauss_newton.usable & ~outside.to(gauss_newton.usable.device)
    # A sequence whose gradient is not finite: its zeroed solution still meets its NaN in the backward
    # pass (0 x NaN), which reaches every input it reads, those the batch shares too (a network's weights).
    batch = tuple(spline.batch_shape)
    finite = torch.stack([torch.isfinite(g.detach()).reshape(*batch, -1).all(-1) for g in gradients]).all(0)
    connected = [i for i, g in enumerate(gradients) if g.requires_grad]

    def hvp(vectors: list[torch.Tensor]) -> list[torch.Tensor]:
        with torch.enable_grad():
            found = torch.autograd.grad(
                [gradients[i] for i in connected], leaves, [vectors[i] for i in connected], retain_graph=True, allow_unused=True
            )
        products = [torch.zeros_like(v) if h is None else h for h, v in zip(found, vectors)]
        return [h + d for h, d in zip(products, gauss_newton.ridge_matvec(vectors))]

    def solve(vectors: list[torch.Tensor]) -> list[torch.Tensor]:
        if not bool(finite.all()):
            failed = (~finite).flatten().nonzero().flatten().tolist()
            message = (
                f"implicit gradient: sequences {failed} have a non-finite cost gradient at the solution (non-finite "
                "measurements or weights): their solutions are cut, but the backward pass carries their NaN into every input "
                "they read, an input the batch shares too (a network's weights): leave them out of such a batch"
            )
            warnings.warn(message, ImplicitGradientWarning, stacklevel=2)
        # An unread global's rows are zero: its incoming gradient, which reaches nothing, is dropped
        # rather than left to the solve (where the ridge alone would scale it by 1 / ridge).
        vectors = gauss_newton.cut([v.detach() if i in connected else torch.zeros_like(v) for i, v in enumerate(vectors)])
        if not bool((gauss_newton.usable | ~finite).all()):
            failed = (~gauss_newton.usable & finite).flatten().nonzero().flatten().tolist()
            message = (
                f"implicit gradient: sequences {failed} have no positive definite Gauss-Newton matrix (times outside their "
                f"spline, or directions too weakly constrained for ridge = {ridge:g}: a larger ridge): their gradients are zero"
            )
            warnings.warn(message, ImplicitGradientWarning, stacklevel=2)
        if hessian == "gauss-newton":
            return gauss_newton(vectors)
        return _conjugate_gradients(hvp, gauss_newton, vectors, nb, max_cg_iterations, cg_tolerance)

    corrections = _ImplicitCorrection.apply(solve, *gradients)
    return {reference_name: reference} | {name: t.detach() + c for name, t, c in zip(names, tensors, corrections)}


def unrolled_gauss_newton(
    objective: nn.Module,
    spline: SE3Spline | SplitSpline,
    terms: Sequence[Term],
    *,
    iterations: int = 5,
    damping: float = 1e-6,
    initial: Mapping[str, torch.Tensor] | None = None,
) -> SolverResult:
    """A fixed number of damped Gauss-Newton steps inside autograd (module docstring).

    Each step solves ``(J^T J + damping · diag(J^T J)) δ = -J^T r`` with the banded factorisation, moves
    the control poses by left increments and the globals additively; no step is rejected, so the map
    from inputs to output is smooth where the steps are. The objective is left at the last iterate
    (detached).

    Args:
        objective: the module holding the spline and the globals.
        spline: the trajectory (recentred first if its ``control_tangent`` is not zero).
        terms: the residual terms.
        iterations: steps to take.
        damping: Levenberg-Marquardt damping relative to the diagonal, fixed.
        initial: starting values of globals, by name (e.g. a network's guesses): gradients flow to them.

    Returns:
        A :class:`~torchspline.solvers.SolverResult` with ``cost`` at the start and the end and
        ``parameters``: the spline's ``reference_poses`` and ``control_tangent`` (zero) and the globals,
        differentiable.

    Raises:
        ShapeError: ``initial`` names something that is not a global, or has the wrong shape.
        TorchsplineError: a step's damped Gauss-Newton matrix is not positive definite for some
            sequence (non-finite residuals), naming them; the objective is left at the start.
    """
    spline.recenter_()
    globals_ = _global_parameters(objective, spline)
    names, _ = _unknowns(objective, spline)  # the spline's tangent, then the globals' names
    initial = dict(initial or {})
    for name, value in initial.items():
        match = [p for n, p in globals_ if n == name]
        if not match:
            raise ShapeError(f"initial values are for globals {[n for n, _ in globals_]}, got {name!r}")
        if value.shape != match[0].shape:
            raise ShapeError(f"initial {name} must have shape {tuple(match[0].shape)}, got {tuple(value.shape)}")
    values = [initial.get(n, p.detach()) for n, p in globals_]
    with torch.no_grad():  # the start's cost at the starting values (the objective ends at the last iterate anyway)
        for (_, p), value in zip(globals_, values):
            p.copy_(value)
    result = SolverResult(cost=[float(_cost(objective, spline, terms).sum())])
    start = reference = spline.reference_poses
    try:
        for _ in range(iterations):
            spline.reference_poses = reference
            band, border, corner, grad_b, grad_g, sizes = _linearise(objective, spline, terms, globals_, values=values, graph=True)
            damped, damped_corner = damped_system(band, corner, *marquardt_diagonal(band, corner), damping)
            step_b, step_g, ok = bordered_solve_ex(damped, border, damped_corner, -grad_b, -grad_g)
            if not bool(ok.all()):
                failed = (~ok).flatten().nonzero().flatten().tolist()
                raise TorchsplineError(
                    f"unrolled_gauss_newton: at step {result.iterations + 1}, sequences {failed} (of the flattened batch) have no "
                    "positive definite damped Gauss-Newton matrix (a non-finite cost, or too little damping): expected "
                    "finite residuals for every sequence; solve the others without them"
                )
            reference = pose_from_parts(*spline.apply_increments(step_b, reference))
            offset, stepped = 0, []
            for value, n in zip(values, sizes):
                stepped.append(value + step_g[..., offset : offset + n].reshape(value.shape))
                offset += n
            values = stepped
            result.iterations += 1
    except BaseException:
        spline.reference_poses = start.detach()  # not a graph-carrying iterate
        raise
    spline.reference_poses = reference.detach().clone()
    with torch.no_grad():
        for (_, p), value in zip(globals_, values):
            p.copy_(value)
    result.cost.append(float(_cost(objective, spline, terms).sum()))
    result.reason = f"took the {iterations} unrolled steps asked (no convergence test)"
    reference_name = names[0].removesuffix("control_tangent") + "reference_poses"
    result.parameters = {reference_name: reference, names[0]: torch.zeros_like(spline.control_tangent), **dict(zip(names[1:], values))}
    return result
