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
        import torch._functorch.config as functorch_config

        functorch_config.donated_buffer = False  # as spline._compile sets it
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
        # A second backward through the same graph (retain_graph, as the implicit gradients' Hessian-
        # vector products): inductor's donated buffers refused it.
        spline.zero_grad()
        loss = torch.cat([o.flatten(-2) if o.ndim == 3 else o for o in spline.evaluate(t, derivatives=2)], -1).sin().sum()
        loss.backward(retain_graph=True)
        loss.backward()
        assert torch.allclose(spline.control_tangent.grad, 2 * eager_grad, atol=2e-9)
    for a, b in zip(eager_out, compiled_out):
        assert torch.allclose(a, b, atol=1e-10)
    assert torch.allclose(eager_grad, compiled_grad, atol=1e-9)
    # Leaving the block restores the eager kernels.
    assert spline_module._kernel("lie") is spline_module._EAGER["lie"]


def _kernel_calls(evaluate) -> dict[str, tuple]:
    """The arguments ``evaluate()`` passes to each (eager) spline kernel (``spline._EAGER``), by name."""
    calls, saved = {}, dict(spline_module._EAGER)

    def recorder(name):
        def record(*arguments):
            calls.setdefault(name, arguments)
            return saved[name](*arguments)

        return record

    try:
        spline_module._EAGER.update({name: recorder(name) for name in saved})
        evaluate()
    finally:
        spline_module._EAGER.update(saved)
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


def test_the_switch_holds_for_its_own_blocks_threads_and_order_of_exits():
    # A global dict, saved and restored per instance, leaked the compiled kernels to the whole process:
    # blocks that ended out of order, one instance entered twice, another thread's block. No kernel is
    # called here, so nothing compiles.
    import contextlib
    import threading

    def compiled() -> bool:
        return spline_module._compiled_active()

    with contextlib.ExitStack() as stack:
        a, b = compiled_kernels(), compiled_kernels()
        stack.enter_context(a)
        stack.enter_context(b)
        a.__exit__(None, None, None)  # a ends first: b's block is still open
        stack.pop_all()
        assert compiled()
        b.__exit__(None, None, None)
    assert not compiled()
    fast = compiled_kernels()
    with fast:
        with fast:
            assert compiled()
        with compiled_kernels(enabled=False):
            assert not compiled()
        assert compiled()
    assert not compiled()
    seen, inside, release = [], threading.Event(), threading.Event()

    def worker() -> None:
        with compiled_kernels():
            inside.set()
            release.wait(10)

    thread = threading.Thread(target=worker)
    thread.start()
    inside.wait(10)
    seen.append(compiled())  # this thread opened no block while the other's is open
    release.set()
    thread.join()
    assert seen == [False] and not compiled()
    # One instance open in two threads at once: each thread's exit closes its own block.
    shared, both_inside, after = compiled_kernels(), threading.Barrier(2), {}

    def user(name: str) -> None:
        with shared:
            both_inside.wait(10)
        both_inside.wait(10)
        after[name] = compiled()

    threads = [threading.Thread(target=user, args=(name,)) for name in "ab"]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert after == {"a": False, "b": False}
    assert spline_module._kernel("lie") is spline_module._EAGER["lie"]


def test_the_number_of_control_poses_does_not_recompile(monkeypatch):
    # torch.take_along_dim in the gather guarded K: every number of control poses compiled a graph of
    # its own (93 s each through inductor) until dynamo's recompile limit of 8 sent the rest to eager.
    # Counted through aot_eager, which has inductor's guards without its code generation (seconds).
    import torch._dynamo.testing

    counter = torch._dynamo.testing.CompileCounterWithBackend("aot_eager")
    monkeypatch.setitem(spline_module._COMPILED, "lie", torch.compile(spline_module._EAGER["lie"], dynamic=True, backend=counter))
    graphs = []
    for knots in (12, 13, 17):
        spline = SE3Spline.from_poses(random_walk_poses(knots, seed=knots), dt=0.1)
        start, end = spline.time_range
        t = torch.linspace(start, end, 200, dtype=torch.float64)
        with torch.no_grad():
            eager = spline.evaluate(t, derivatives=2)
            with compiled_kernels():
                compiled = spline.evaluate(t, derivatives=2)
        graphs.append(counter.frame_count)
        for a, b in zip(eager, compiled):
            assert torch.allclose(a, b, atol=1e-10)
    torch._dynamo.reset()
    assert graphs[1] == graphs[2] == graphs[0] > 0, graphs


@pytest.mark.parametrize(
    "data_batch, index_batch", [((), ()), ((), (512, 3)), ((1,), (3,)), ((2, 3), ()), ((2, 1), (1, 3)), ((4,), (2, 4)), ((2,), (2,))]
)
def test_the_gather_broadcasts_as_take_along_dim(data_batch, index_batch):
    # The index_select gather (no recompiles per K under torch.compile) against take_along_dim; the data is
    # offset, not expanded (expanded, an unbatched spline was copied once per row of a (512, 32) query).
    from torchspline._kernels import gather

    data = torch.randn(*data_batch, 7, 3, 2, dtype=torch.float64)
    index = torch.randint(0, 7, (*index_batch, 5))
    batch = torch.broadcast_shapes(data_batch, index_batch)
    expected = torch.take_along_dim(data.expand(*batch, 7, 3, 2), index.expand(*batch, 5)[..., None, None], dim=len(batch))
    assert torch.equal(gather(data, index, 2), expected)
    assert gather(data, index[..., :0], 2).shape == (*batch, 0, 3, 2)
