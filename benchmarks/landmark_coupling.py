"""The landmark solver's Schur complement of the tracks: the coupling by rows against the dense product.

Work: the coupling ``H_lx`` of a fusion problem's shape, ``K`` knots at 0.1 s (6 columns each) and
``G = 6`` globals, with ``L`` tracks that start at random knots and span 2-20 knots (every observation
touching its reference's segment, its own and the globals), added in chunks as the solver adds them.
Timed, best of 3 after a warm-up: the Schur update ``H - H_lxᵀ W H_lx`` of the reduced matrix by
:meth:`~torchspline.solvers._coupling.LandmarkCoupling.subtract_gram` (rows grouped, one product per
group) against the dense ``addmm`` with ``H_lx`` dense, as the solver did before 2026-12-24, and the
coupling's memory either way. The two updates are compared. Sizes as 20 s, 60 s and 180 s recordings
(the simulated ones of ``torchspline simulate --tracks`` have about 135 tracks a second).

Run: ``python benchmarks/landmark_coupling.py [seconds ...]`` (default 20 60 180; the dense product
is skipped above 60 s, where it would take minutes: 2 L N² flops).
"""

from __future__ import annotations

import sys

import torch
from common import best_of, cpu_name

from torchspline.solvers._coupling import LandmarkCoupling

F64 = torch.float64
BLOCK, ORDER, GLOBALS = 6, 4, 6


def coupling(seconds: float, seed: int = 0) -> LandmarkCoupling:
    generator = torch.Generator().manual_seed(seed)
    knots = int(seconds * 10) + ORDER - 1
    tracks = int(135 * seconds)
    n_local = BLOCK * knots
    found = LandmarkCoupling(tracks, n_local + GLOBALS, n_local, F64, torch.device("cpu"))
    reference = torch.randint(0, knots - 20 - ORDER, (tracks,), generator=generator)
    span = torch.randint(2, 20, (tracks,), generator=generator)
    observations = 15
    landmark = torch.arange(tracks).repeat_interleave(observations)
    segment_a = reference[landmark]
    segment_b = segment_a + (torch.rand(len(landmark), generator=generator) * span[landmark]).long()
    local = torch.arange(BLOCK * ORDER)
    columns = torch.cat(
        [
            (segment_a * BLOCK).unsqueeze(-1) + local,
            (segment_b * BLOCK).unsqueeze(-1) + local,
            torch.arange(n_local, n_local + GLOBALS).expand(len(landmark), -1),
        ],
        -1,
    )
    values = torch.randn(columns.shape, generator=generator, dtype=F64)
    key = segment_a * knots + segment_b
    for start in range(0, len(landmark), 8192):
        rows = slice(start, start + 8192)
        found.add(landmark[rows], columns[rows], values[rows], key[rows])
    found.finalise()
    return found


def main(durations: list[float]) -> None:
    print(f"{cpu_name()}, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print("| recording (s) | L | N | coupling by rows (MB) | dense (MB) | by rows (s) | dense addmm (s) | max difference |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for seconds in durations:
        c = coupling(seconds)
        weights = torch.rand(c.landmarks, dtype=F64) + 0.5
        which = torch.arange(c.landmarks)
        start = torch.zeros(c.n, c.n, dtype=F64)
        by_rows = start.clone()
        t_rows = best_of(lambda: c.subtract_gram(by_rows.copy_(start), weights, which), repeats=3)
        stored = (c.values.numel() + c.global_part.numel()) * 8 + (c.entry_row.numel() + c.entry_column.numel()) * 8
        dense_mb = c.landmarks * c.n * 8 / 1e6
        if seconds <= 60:
            dense = c.to_dense()
            t_dense = best_of(lambda: torch.addmm(start, dense.mT, weights.unsqueeze(-1) * dense, alpha=-1.0), repeats=3)
            expected = torch.addmm(start, dense.mT, weights.unsqueeze(-1) * dense, alpha=-1.0)
            difference = f"{float((by_rows - expected).abs().max() / expected.abs().max()):.1e}"
            dense_time = f"{t_dense:.3f}"
        else:
            difference, dense_time = "-", "-"
        print(f"| {seconds:g} | {c.landmarks} | {c.n} | {stored / 1e6:.1f} | {dense_mb:.0f} | {t_rows:.3f} | {dense_time} | {difference} |")


if __name__ == "__main__":
    main([float(a) for a in sys.argv[1:]] or [20.0, 60.0, 180.0])
