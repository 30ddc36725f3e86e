"""Jacobians of functions whose rows are independent, by reverse mode.

Linearising a spline problem needs, for every residual row (or knot), the derivatives of a few
outputs with respect to that row's own inputs. When row ``m`` of the outputs depends only on row ``m``
of the inputs, one backward pass per output component gives every row's Jacobian at once: the
gradient of the sum over rows is the stack of the rows' gradients.

Why reverse mode: in torch 2.13 a forward-mode (``torch.func.jvp`` / ``jacfwd``) operation between a
tensor with a tangent and one without (a constant, a measurement, a Python number) computes the
missing tangent's shape on the meta device through Python meta functions, about 90 µs per operation
against 2 µs for a plain one, and a spline linearisation is thousands of such operations. Measured on
the 2-core CI VM, 200 elementwise operations on 3000 float64 values: 0.3 ms plain, 19 ms as one
``jvp`` (2 ms when the constant is given a zero tangent), 1.1 ms forward and backward, 2.2 ms with
six batched backward passes (``benchmarks/linearisation.py``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def rowwise_jacobian(outputs: torch.Tensor, inputs: Sequence[torch.Tensor], *, create_graph: bool = False) -> list[torch.Tensor]:
    """Each row's Jacobian of ``outputs`` with respect to its own rows of ``inputs``.

    Args:
        outputs: ``(*R, n)``; row ``r`` must depend on row ``r`` of every input only (otherwise the
            result sums the rows that share an input).
        inputs: tensors ``(*R, *E_i)`` that require grad.
        create_graph: keep the Jacobians differentiable (double backward).

    Returns:
        One ``(*R, n, *E_i)`` tensor per input (zeros where an output does not depend on it).
    """
    n = outputs.shape[-1]
    eye = torch.eye(n, dtype=outputs.dtype, device=outputs.device)
    seeds = eye.reshape(n, *([1] * (outputs.ndim - 1)), n).expand(n, *outputs.shape)
    grads = torch.autograd.grad(outputs, list(inputs), seeds, is_grads_batched=True, allow_unused=True, create_graph=create_graph)
    jacobians = []
    for grad, value in zip(grads, inputs):
        if grad is None:
            grad = value.new_zeros(n, *value.shape)
        rows = outputs.ndim - 1
        jacobians.append(grad.movedim(0, rows))
    return jacobians
