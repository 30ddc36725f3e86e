r"""Levenberg-Marquardt for spline problems: banded in the control poses, a dense border for the rest.

A spline problem's unknowns are the control-pose increments ``control_tangent`` ``(K, 6)`` of one
trajectory and a handful of global parameters (extrinsics, time offsets, line delay, biases, gravity,
intrinsics). Each residual row depends on the ``order`` control poses of the one segment it is
evaluated in and on the globals, so :math:`J^\top J` is block-banded with a dense border, solved by
:func:`~torchspline.solvers.banded.bordered_solve` in :math:`O(K)`.

Jacobians: a *term* is a function ``term(objective, trajectory)`` that returns whitened residuals
``(M, d)`` and evaluates the trajectory once per row (through ``trajectory.evaluate``). A linearisation
runs each term twice. First with a recording trajectory that evaluates the spline and the derivatives
of its outputs (pose, velocities, accelerations) with respect to each query's ``order`` control-pose
increments and its time: in closed form for :class:`~torchspline.SE3Spline`
(:meth:`~torchspline.SE3Spline.local_jacobians`), by reverse mode otherwise. Then under
``torch.func.jacfwd`` with respect to one increment of those outputs shared by every row and to the
globals, the trajectory replayed as a first-order function of both; since each row depends only on
its own query, that gives every row's Jacobian blocks in one pass through the term's own operations,
and the chain rule through the recorded derivatives the control-pose blocks. The first pass also
records an autograd graph from the globals, and the second carries tangent directions only for the
globals that graph reaches (a reprojection term never reads an IMU bias), and for the spline outputs
in which one backward pass through that graph finds a non-zero derivative at this point (an IMU term
never reads the position or the world-frame velocity; the others' Jacobian columns are zero here, so
leaving them out is exact). (Forward mode through
the spline itself, :class:`LocalTrajectory`, is what the unrolled solver differentiates; it gives the
same blocks, tests/test_lm.py, at 2-3 times the cost.) Terms that never evaluate the trajectory
(priors) contribute to the globals only. A term that knows its Jacobians in the spline outputs and
the globals (a :class:`~torchspline._term_linearisation.ClosedFormTerm`, such as the IMU's,
:func:`~torchspline.residuals.imu_term`, the measured poses', :func:`~torchspline.residuals.pose_term`,
and the target reprojection's, :func:`~torchspline.residuals.target_term`) returns them in place of
the second pass.

Steps that raise the cost, produce non-finite values or leave the spline's time range are rejected
and the damping raised; the result records why the solver stopped.

Batches: a spline with batch shape ``B`` (``control_tangent`` ``(*B, K, 6)``) and globals whose shapes
lead with ``B`` are ``prod(B)`` independent problems solved together. Terms then return
``(*B, ..., d)`` residuals (rows that pad a shorter sequence set to zero by the term), every sequence has
its own damping, accepts or rejects its own steps and stops on its own; one linearisation serves all.
A step that takes one sequence's queries outside its range (or past its own end in a batch padded to
the longest, :attr:`~torchspline.SE3Spline.sequence_segments`) rejects that sequence's step alone
(:meth:`~torchspline.SE3Spline.out_of_range_sequences`), as it would be rejected alone.
Jacobians with respect to a global are taken with respect to one increment shared by the batch: since
sequence ``b``'s residuals depend only on sequence ``b``'s parameters, that gives every sequence's
blocks without a ``B × B`` Jacobian.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import nn

from ..spline import SE3Spline, SplitSpline
from ._system import LocalTrajectory, SolverResult, Term, _cost, _global_parameters, _linearise, damped_system, marquardt_diagonal
from .banded import bordered_solve_ex
from .implicit import check_hessian, implicit_parameters

__all__ = ["LocalTrajectory", "SolverResult", "levenberg_marquardt"]


def _where(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.where(mask.reshape(tuple(mask.shape) + (1,) * (a.ndim - mask.ndim)), a, b)


def _largest(values: torch.Tensor, nb: int) -> torch.Tensor:
    """The largest magnitude per sequence, ``(*B,)`` for ``values`` ``(*B, ...)``."""
    return values.detach().abs().reshape(*values.shape[:nb], -1).amax(-1)


def levenberg_marquardt(
    objective: nn.Module,
    spline: SE3Spline | SplitSpline,
    terms: Sequence[Term],
    *,
    max_iterations: int = 30,
    tolerance: float = 1e-10,
    step_tolerance: float = 1e-12,
    initial_damping: float = 1e-8,
    callback: Callable[[int, float], None] | None = None,
    differentiable: bool = False,
    hessian: str = "exact",
    ridge: float | None = None,
) -> SolverResult:
    """Minimise the sum of squares of ``terms`` over the spline's control poses and the globals.

    The globals are the parameters of ``objective`` that require grad and do not belong to
    ``spline``; freeze one with ``requires_grad_(False)``. The spline's increments are folded into its
    references after every iteration. With a batched spline, every global must lead with its batch
    shape, and the sequences are solved together but converge on their own (module docstring).

    Args:
        objective: a module holding the spline and every global parameter.
        spline: the trajectory (``objective`` must contain it), batch shape ``B`` (may be empty).
        terms: residual functions ``term(objective, trajectory) -> (*B, ..., d)``; see the module docstring.
        max_iterations: linearisations at most.
        tolerance: a sequence stops when the relative cost decrease of an accepted step is below this.
        step_tolerance: or when no parameter of an accepted step changed by more than this times the
            sequence's parameter scale (the largest of 1, the control poses' positions and the
            globals' values, in their units): on exact data the cost ends at the level of float
            rounding, where steps that round it down by a few percent would go on to
            ``max_iterations``.
        initial_damping: Levenberg-Marquardt damping relative to the diagonal, to start with; lowered
            0.3x after each accepted step, raised 10x after each rejected one. 1e-8 rather than the
            customary 1e-4: a larger start held back the directions the data pin down weakly (biases
            against a trajectory's slow drift) for iterations after the rest had converged. The
            simulated 10 s mocap sequences take 8-9 iterations in all instead of 12-13, the same
            ``T_body_imu`` to 1e-8 rad; target-free fusion of a simulated minute 4 + 3 instead of 9 + 6,
            27 µm from the fully converged trajectory instead of 430 µm (docs/benchmarks.md).
        callback: called with (iteration, total cost) after every iteration that accepted a step (a
            progress bar).
        differentiable: also return the solution as tensors differentiable in what the terms read
            (measurements, weights, a network's outputs) by the implicit function theorem, in
            ``result.parameters`` (:func:`~torchspline.solvers.implicit.implicit_parameters`).
        hessian: for ``differentiable``: "exact" or "gauss-newton".
        ridge: for ``differentiable``: :func:`~torchspline.solvers.implicit.implicit_parameters`' ridge
            (None: its default for the spline's dtype).

    Returns:
        A :class:`SolverResult` (with ``sequences`` for a batch); parameters are updated in place, never
        to non-finite values or to a higher cost.

    Raises:
        ShapeError: a global whose shape does not lead with the spline's batch shape, or an unknown
            ``hessian`` (before any iteration).
    """
    check_hessian(hessian)  # before any iteration
    globals_ = _global_parameters(objective, spline)
    batch = tuple(spline.batch_shape)
    flat = math.prod(batch)
    current = _cost(objective, spline, terms)
    results = [SolverResult() for _ in range(flat)]
    active = torch.isfinite(current)
    for b in (~active).flatten().nonzero().flatten().tolist():
        results[b].reason = "the initial cost is not finite"
    for b, value in enumerate(current.flatten().tolist()):
        results[b].cost.append(value)
    totals = [float(current[active].sum())]
    damping = torch.full(batch, float(initial_damping), dtype=current.dtype, device=current.device)
    for iteration in range(max_iterations):
        if not bool(active.any()):
            break
        for b in active.flatten().nonzero().flatten().tolist():
            results[b].iterations = iteration + 1
        # Clamped, not refused: the times of a sequence whose initial cost was not finite (inactive).
        with spline.out_of_range_sequences():
            band, border, corner, grad_b, grad_g, sizes = _linearise(objective, spline, terms, globals_)
        gradient_max = torch.cat([grad_b.flatten(len(batch)), grad_g], -1).abs().amax(-1)
        diag_b, diag_g = marquardt_diagonal(band, corner)
        saved_b = spline.control_tangent.detach().clone()
        saved_g = [p.detach().clone() for _, p in globals_]
        committed_b, committed_g = saved_b, list(saved_g)  # replaced, never written in place
        accepted = torch.zeros(batch, dtype=torch.bool, device=current.device)
        candidate = current.clone()
        pending = active.clone()
        while bool(pending.any()):
            trial, damped_corner = damped_system(band, corner, diag_b, diag_g, damping + 1e-12)
            step_b, step_g, solved = bordered_solve_ex(trial, border, damped_corner, -grad_b, -grad_g)
            trying = pending & solved
            with torch.no_grad():
                spline.control_tangent.copy_(_where(trying, saved_b + step_b.to(saved_b.dtype), committed_b))
                offset = 0
                for (_, p), old, kept, n in zip(globals_, saved_g, committed_g, sizes):
                    step = step_g[..., offset : offset + n].reshape(p.shape).to(p.dtype)
                    p.copy_(_where(trying, old + step, kept))
                    offset += n
            trial_cost = _cost(objective, spline, terms)
            ok = trying & torch.isfinite(trial_cost) & (trial_cost <= current)
            accepted |= ok
            candidate = torch.where(ok, trial_cost, candidate)
            committed_b = _where(ok, spline.control_tangent.detach(), committed_b)
            committed_g = [_where(ok, p.detach(), kept) for (_, p), kept in zip(globals_, committed_g)]
            failed = pending & ~ok
            for b in failed.flatten().nonzero().flatten().tolist():
                results[b].rejected += 1
            damping = torch.where(failed, damping * 10, damping)
            exhausted = failed & (damping > 1e10)
            for b in exhausted.flatten().nonzero().flatten().tolist():
                results[b].reason = "no step decreases the cost (damping exhausted)"
                results[b].converged = bool(gradient_max.flatten()[b] < 1e-8 * (1 + float(current.flatten()[b])))
            active = active & ~exhausted
            pending = pending & ~ok & ~exhausted
        with torch.no_grad():
            spline.control_tangent.copy_(committed_b)
            for (_, p), kept in zip(globals_, committed_g):
                p.copy_(kept)
            step_max = _largest(committed_b - saved_b, nb=len(batch))
            scale = torch.maximum(_largest(spline.reference_poses[..., :3, 3], nb=len(batch)), torch.ones_like(step_max))
            for old, kept in zip(saved_g, committed_g):
                step_max = torch.maximum(step_max, _largest(kept - old, nb=len(batch)))
                scale = torch.maximum(scale, _largest(kept, nb=len(batch)))
        spline.recenter_()
        decrease = (current - candidate) / current.clamp_min(1e-300)
        current = torch.where(accepted, candidate, current)
        damping = torch.where(accepted, (damping * 0.3).clamp_min(1e-12), damping)
        small_step = step_max <= step_tolerance * scale
        stopped = accepted & ((decrease < tolerance) | small_step)
        for b in accepted.flatten().nonzero().flatten().tolist():
            results[b].cost.append(float(current.flatten()[b]))
        for b in stopped.flatten().nonzero().flatten().tolist():
            results[b].converged = True
            if float(decrease.flatten()[b]) < tolerance:
                results[b].reason = f"relative cost decrease {float(decrease.flatten()[b]):.1e} below tolerance {tolerance:.0e}"
            else:
                relative = float(step_max.flatten()[b] / scale.flatten()[b])
                results[b].reason = f"largest step {relative:.1e} of the parameter scale, below step_tolerance {step_tolerance:.0e}"
        active = active & ~stopped
        if bool(accepted.any()):
            totals.append(float(current[torch.isfinite(current)].sum()))
            if callback is not None:
                callback(iteration, totals[-1])
    for b in active.flatten().nonzero().flatten().tolist():
        results[b].reason = f"reached max_iterations = {max_iterations}"
    parameters = implicit_parameters(objective, spline, terms, hessian=hessian, ridge=ridge) if differentiable else {}
    if not batch:
        results[0].parameters = parameters
        return results[0]
    reasons = sorted({r.reason for r in results})
    return SolverResult(
        parameters=parameters,
        cost=totals,
        converged=all(r.converged for r in results),
        reason=reasons[0] if len(reasons) == 1 else "; ".join(reasons),
        iterations=max(r.iterations for r in results),
        rejected=sum(r.rejected for r in results),
        sequences=results,
    )
