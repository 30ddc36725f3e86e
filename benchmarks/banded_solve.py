"""The block-banded Cholesky factorisation and solve against the number of blocks grouped per step.

Work: a random symmetric positive-definite band of cubic SE(3) spline shape (``W = 4`` blocks of
``6 x 6``), the Gauss-Newton matrix of ``K`` control poses (203 knots: a 10 s recording at 0.05 s;
1203: 60 s; 2900: EuRoC V1_01_easy's 145 s), and a batch of 8 x 203; factorised and solved for 16
right-hand sides (as ``bordered_solve`` does for its border columns). ``group`` is
``block_banded_cholesky_ex``'s blocks per dense step (default 8). The benchmark checks every grouping
against a dense solve on the smallest case.

Best of 5 after a warm-up, ms. Run: ``python benchmarks/banded_solve.py``.
"""

from __future__ import annotations

import torch
from common import best_of, cpu_name

from torchspline.solvers import BlockBandedMatrix, block_banded_cholesky_ex, block_banded_solve

GROUPS = (4, 6, 8, 12, 16, 32)


def problem(batch: tuple[int, ...], knots: int) -> tuple[BlockBandedMatrix, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    matrix = BlockBandedMatrix.zeros(batch, knots, 4, 6, dtype=torch.float64)
    jacobian = torch.randn(*batch, 10 * knots, 6, 24, generator=gen, dtype=torch.float64)
    matrix.add_local(torch.randint(0, knots - 3, (*batch, 10 * knots), generator=gen), jacobian.mT @ jacobian)
    matrix.add_diagonal(1.0)
    return matrix, torch.randn(16, *batch, knots, 6, generator=gen, dtype=torch.float64)


def main() -> None:
    print(f"{cpu_name()}, {torch.get_num_threads()} threads, torch {torch.__version__}")
    matrix, rhs = problem((), 203)
    dense = matrix.to_dense()
    expected = torch.linalg.solve(dense, rhs.flatten(-2).unsqueeze(-1)).squeeze(-1)
    for group in GROUPS:
        factor, ok = block_banded_cholesky_ex(matrix, group=group)
        assert bool(ok.all()) and torch.allclose(block_banded_solve(factor, rhs).flatten(-2), expected, atol=1e-9)
    print("| batch | knots | " + " | ".join(f"group {g} (ms)" for g in GROUPS) + " |")
    print("|---|---:|" + "---:|" * len(GROUPS))
    for batch, knots in (((), 203), ((), 1203), ((), 2900), ((8,), 203)):
        matrix, rhs = problem(batch, knots)

        def run(group: int) -> None:
            factor, _ = block_banded_cholesky_ex(matrix, group=group)
            block_banded_solve(factor, rhs)

        times = [1e3 * best_of(lambda g=g: run(g)) for g in GROUPS]
        print(f"| {batch or '()'} | {knots} | " + " | ".join(f"{t:.1f}" for t in times) + " |")


if __name__ == "__main__":
    main()
