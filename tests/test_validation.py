"""The shape helpers of torchspline/_validation.py that the other tests do not reach directly."""

from __future__ import annotations

import itertools
import subprocess
import sys

import pytest
import torch

from torchspline._validation import broadcast_shapes
from torchspline.errors import ShapeError

_SHAPES = [(), (1,), (3,), (0,), (2, 1), (1, 3), (2, 3), (4, 1, 1), (1, 0), (5, 2, 3)]


@pytest.mark.parametrize("count", [1, 2, 3])
def test_broadcast_shapes_agrees_with_torch(count):
    agreed = failed = 0
    for shapes in itertools.product(_SHAPES, repeat=count):
        try:
            expected = torch.broadcast_shapes(*shapes)
        except RuntimeError:
            with pytest.raises(ShapeError, match="broadcast"):
                broadcast_shapes(*shapes)
            failed += 1
            continue
        got = broadcast_shapes(*shapes)
        assert isinstance(got, torch.Size) and got == expected, shapes
        agreed += 1
    # Both outcomes are exercised (from two shapes on): a helper that always raised, or never did, fails.
    assert agreed and (failed or count == 1), (agreed, failed)


def test_broadcast_shapes_error_is_a_value_error_naming_the_shapes():
    with pytest.raises(ValueError, match=r"\(2, 3\), \(4,\)"):
        broadcast_shapes(torch.Size([2, 3]), (4,))
    assert broadcast_shapes() == torch.Size([])


def test_a_spline_fit_does_not_import_sympy():
    # torch.broadcast_shapes' first call imports torch.fx.experimental.symbolic_shapes and sympy, half a
    # second of every process's start-up; a batched spline evaluation and solve must not need them.
    script = """
import sys, torch
from torchspline import SE3Spline
from torchspline.lie import exp_se3
spline = SE3Spline(exp_se3(0.1 * torch.randn(2, 8, 6, dtype=torch.float64)), 0.1)
spline.evaluate(torch.rand(2, 50, dtype=torch.float64) * 0.4, derivatives=2)
print("sympy" in sys.modules, "torch.fx.experimental.symbolic_shapes" in sys.modules)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.split() == ["False", "False"], done.stdout
