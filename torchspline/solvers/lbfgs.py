"""LBFGS on a scalar objective, for learning pipelines that already think in losses.

``torch.optim.LBFGS`` with a strong-Wolfe line search, wrapped so that it reports like
:func:`~torchspline.solvers.levenberg_marquardt` and never leaves parameters at a worse or non-finite
cost: if the run ends there (or the objective raises, e.g. a time shift that left the spline's time
range), the starting values are restored. Only the parameters' gradients are computed (their ``.grad``
is cleared at the end); nothing else the objective reads, a network's weights or inputs, gets one.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch

from ..errors import TorchsplineError
from .lm import SolverResult

__all__ = ["minimize_lbfgs"]


def minimize_lbfgs(
    objective: Callable[[], torch.Tensor],
    parameters: Iterable[torch.nn.Parameter],
    *,
    max_iterations: int = 100,
    max_evaluations: int | None = None,
    history_size: int = 20,
    tolerance_grad: float = 1e-9,
    tolerance_change: float = 1e-12,
) -> SolverResult:
    """Minimise ``objective()`` over the ``parameters`` that require grad.

    Args:
        objective: returns the scalar cost (e.g. ``SplineFusionObjective(...)``'s sum of squares).
        parameters: candidates; those with ``requires_grad`` are optimised.
        max_iterations: LBFGS iterations at most.
        max_evaluations: objective evaluations at most (the strong-Wolfe line search takes one or more
            per iteration); default torch's ``max_iterations * 5 // 4``.
        history_size: LBFGS memory.
        tolerance_grad: stop when the largest gradient entry is below this.
        tolerance_change: stop when cost or step change less than this.

    Returns:
        A :class:`~torchspline.solvers.lm.SolverResult` with the first and final cost; ``converged``
        where the final gradient is within ``tolerance_grad``, or LBFGS stopped on a tolerance rather
        than on ``max_iterations`` or ``max_evaluations``.
    """
    params = [p for p in parameters if p.requires_grad]
    result = SolverResult()
    if not params:
        result.reason = "no parameter requires grad"
        return result
    with torch.no_grad():
        start = float(objective())
    result.cost.append(start)
    saved = [p.detach().clone() for p in params]
    max_evaluations = max_iterations * 5 // 4 if max_evaluations is None else max_evaluations
    optimizer = torch.optim.LBFGS(
        params,
        max_iter=max_iterations,
        max_eval=max_evaluations,
        history_size=history_size,
        line_search_fn="strong_wolfe",
        tolerance_grad=tolerance_grad,
        tolerance_change=tolerance_change,
    )

    def closure() -> torch.Tensor:
        # The parameters' gradients only, by autograd.grad rather than backward(): backward() had summed
        # every evaluation's gradient into whatever else the objective reads (an outer training step's
        # leaves), and backed through a network's graph a second time, which raises.
        loss = objective()
        found = [None] * len(params)
        if torch.isfinite(loss) and loss.requires_grad:
            found = torch.autograd.grad(loss, params, allow_unused=True)
        for p, g in zip(params, found):
            p.grad = g
        return loss.detach()

    try:
        optimizer.step(closure)
        with torch.enable_grad():
            loss = objective()
            gradients = torch.autograd.grad(loss, params, allow_unused=True) if loss.requires_grad else [None] * len(params)
        final = float(loss.detach())
        largest = max((float(g.abs().max()) for g in gradients if g is not None and g.numel()), default=0.0)
    except (TorchsplineError, IndexError) as error:
        # IndexError: torch's strong-Wolfe search fails that way when the cost turns non-finite.
        final, why = float("nan"), f"{type(error).__name__}: {error}"
    except BaseException:
        _restore(params, saved)  # any other error (a LinAlgError, an interrupt) too, then raised
        raise
    else:
        why = "non-finite cost" if final != final or final == float("inf") else ""
    finally:
        for p in params:
            p.grad = None
    state = optimizer.state[optimizer._params[0]]
    result.iterations = int(state.get("n_iter", 0))
    if why or final > start:
        _restore(params, saved)
        result.reason = f"restored the start: {why or 'the cost rose'}"
        result.rejected = 1
        return result
    result.cost.append(final)
    # torch stops on the evaluation budget as silently as on a tolerance (Rosenbrock from (-3, 3): 23 of
    # 30 iterations, 37 evaluations, a gradient of 2.4 reported as converged), and it tests the budget
    # first: the final gradient decides where it is within tolerance.
    if largest <= tolerance_grad:
        result.converged = True
        result.reason = f"converged (largest gradient entry {largest:.2g} <= tolerance_grad)"
    elif result.iterations >= max_iterations:
        result.reason = f"reached max_iterations = {max_iterations}"
    elif int(state.get("func_evals", 0)) >= max_evaluations:
        result.reason = f"reached max_evaluations = {max_evaluations} (objective evaluations of the line search)"
    else:
        result.converged = True
        result.reason = "converged (gradient or change below tolerance)"
    return result


def _restore(params: list[torch.nn.Parameter], saved: list[torch.Tensor]) -> None:
    with torch.no_grad():
        for p, old in zip(params, saved):
            p.copy_(old)
