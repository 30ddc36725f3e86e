"""Matplotlib figures written like every other output: to a temporary name beside the destination, then renamed."""

from __future__ import annotations

from pathlib import Path


def save_figure(fig, path: str | Path, *, dpi: int = 100) -> Path:
    """Save ``fig`` as ``path`` (an existing file is replaced only once the new one is complete) and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    temporary = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(temporary, dpi=dpi)
    plt.close(fig)
    temporary.replace(path)
    return path
