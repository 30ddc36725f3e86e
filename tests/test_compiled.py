"""Compiled kernels (torch.compile) give the same values and gradients as the eager ones."""

from __future__ import annotations

import pytest
import torch
from helpers import random_walk_poses

from torchspline import RdSpline, SE3Spline, SplitSpline, compiled_kernels
from torchspline import spline as spline_module


@pytest.mark.slow
@pytest.mark.parametrize("cls, backend", [(SE3Spline, "inductor"), (SplitSpline, "aot_eager")])
def test_compiled_equals_eager(cls, backend, monkeypatch):
    # The SE(3) kernel through inductor, as compiled_kernels() compiles it: 2.2-2.6 min from an empty
    # cache on the 2-core VM, most of it inductor's lowering of the one large graph before its C++
    # compile. The split spline's kernel (another graph of the same code) through dynamo and
    # AOTAutograd only, its forward and backward graphs without inductor's code generation (seconds,
    # against 1.4 min more through inductor).
    if backend != "inductor":
        kernel = torch.compile(spline_module._EAGER["lie"], dynamic=True, backend=backend)
        monkeypatch.setitem(spline_module._COMPILED, "lie", kernel)
    spline = cls.from_poses(random_walk_poses(12, seed=1), dt=0.1)
    start, end = spline.time_range
    t = torch.linspace(start, end, 301, dtype=torch.float64)

    def run():
        spline.zero_grad()
        out = spline.evaluate(t, derivatives=2)
        torch.cat([o.flatten(-2) if o.ndim == 3 else o for o in out], -1).sin().sum().backward()
        return [o.detach() for o in out], spline.control_tangent.grad.clone()

    eager_out, eager_grad = run()
    with compiled_kernels():
        compiled_out, compiled_grad = run()
    for a, b in zip(eager_out, compiled_out):
        assert torch.allclose(a, b, atol=1e-10)
    assert torch.allclose(eager_grad, compiled_grad, atol=1e-9)
    # Leaving the block restores the eager kernels.
    assert spline_module._KERNELS == spline_module._EAGER


def _kernel_calls(evaluate) -> dict[str, tuple]:
    """The arguments ``evaluate()`` passes to each spline kernel (``spline._KERNELS``), by name."""
    calls, saved = {}, dict(spline_module._KERNELS)

    def recorder(name):
        def record(*arguments):
            calls.setdefault(name, arguments)
            return saved[name](*arguments)

        return record

    try:
        spline_module._KERNELS.update({name: recorder(name) for name in saved})
        evaluate()
    finally:
        spline_module._KERNELS.update(saved)
    return calls


@pytest.mark.parametrize("cls", [SE3Spline, SplitSpline, RdSpline])
def test_the_kernels_compile_to_one_graph(cls):
    # A graph break splits the fused kernel and recompiles per shape: a plain-Python helper that
    # torch.compile could not trace (max() of a generator in _validation.broadcast_shapes) broke the
    # SE(3) kernel into 8 graphs, and the compiled kernel ran at 819 against 256 ns a query (1M float64
    # queries, two derivatives). test_compiled_equals_eager still passes with breaks; torch._dynamo.explain
    # traces without compiling, in seconds.
    if cls is RdSpline:
        spline = RdSpline(torch.randn(12, 3, dtype=torch.float64), dt=0.1)
    else:
        spline = cls.from_poses(random_walk_poses(12, seed=1), dt=0.1)
    start, end = spline.time_range
    t = torch.linspace(start, end, 31, dtype=torch.float64)
    calls = _kernel_calls(lambda: spline.evaluate(t, derivatives=2))
    if cls is not RdSpline:
        local = torch.zeros(31, spline.order, 6, dtype=torch.float64)
        calls["lie local"] = _kernel_calls(lambda: spline.evaluate_local(t, local))["lie"]
    assert calls
    for name, arguments in calls.items():
        kernel = spline_module._EAGER[name.split()[0]]
        explanation = torch._dynamo.explain(kernel)(*arguments)
        torch._dynamo.reset()
        reasons = [reason.reason.splitlines()[0] for reason in explanation.break_reasons]
        assert (explanation.graph_count, explanation.graph_break_count) == (1, 0), (name, reasons)
