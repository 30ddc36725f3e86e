"""A plot of an estimated trajectory against the true one, after the SE(3) alignment of the ATE.

Needs matplotlib (the ``plot`` extra); :func:`write_trajectory_plot` returns None without it.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ._figures import save_figure
from ._validation import check_shape
from .metrics import align_positions

__all__ = ["write_trajectory_plot"]


def write_trajectory_plot(
    path: str | Path, t_s: torch.Tensor, estimate_m: torch.Tensor, truth_m: torch.Tensor | None = None, *, title: str = ""
) -> Path | None:
    """Plot positions seen from above and over time, the estimate aligned onto the truth where given.

    Args:
        path: the PNG to write (written to a temporary name, then renamed).
        t_s: the positions' times, float64 s, ``(N,)``.
        estimate_m: estimated positions, metres, ``(N, 3)``.
        truth_m: true positions at the same times, ``(N, 3)``, or None.
        title: a title line (the ATE is added where there is a truth).

    Returns:
        The path written, or None when matplotlib is not installed.

    Raises:
        ShapeError: shapes other than ``(N,)`` and ``(N, 3)``, or fewer than 3 positions with a truth.
    """
    n = check_shape(estimate_m, "estimate_m", ("N", 3))["N"]
    check_shape(t_s, "t_s", (n,))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    estimate = estimate_m.detach().cpu().to(torch.float64)
    heading = title or "trajectory"
    truth = None
    if truth_m is not None:
        truth = truth_m.detach().cpu().to(torch.float64)
        alignment = align_positions(estimate, truth)
        estimate = estimate @ alignment.rotation.T + alignment.translation
        heading += f": ATE {alignment.rms_m * 1e3:.2f} mm after SE(3) alignment"
    t = t_s.detach().cpu()
    fig, (top, time_ax) = plt.subplots(1, 2, figsize=(13, 5.5))
    if truth is not None:
        top.plot(truth[:, 0], truth[:, 1], color="k", lw=1.0, label="truth")
    top.plot(estimate[:, 0], estimate[:, 1], color="C3", lw=1.0, ls="--", label="estimate")
    top.set(xlabel="x (m)", ylabel="y (m)", title="seen from above", aspect="equal")
    top.legend()
    for i, axis in enumerate("xyz"):
        if truth is not None:
            time_ax.plot(t, truth[:, i], color=f"C{i}", lw=1.0, label=f"{axis} truth")
        time_ax.plot(t, estimate[:, i], color=f"C{i}", lw=1.0, ls="--", label=f"{axis} estimate")
    time_ax.set(xlabel="time (s)", ylabel="position (m)", title="positions over time")
    time_ax.legend(ncol=3, fontsize=8)
    fig.suptitle(heading)
    fig.tight_layout()
    return save_figure(fig, path)
