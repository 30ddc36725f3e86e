"""Matplotlib figures written like every other output: to a temporary name beside the destination, then renamed."""

from __future__ import annotations

from pathlib import Path

from .io.errors import OutputFileError


def figure_format(path: str | Path) -> str:
    """The image format ``path`` is written in: its suffix, PNG where it has none.

    Raises:
        OutputFileError: a suffix matplotlib cannot write, naming the path (callers check before long work).
    """
    from matplotlib.backend_bases import FigureCanvasBase

    path = Path(path)
    image_format = path.suffix[1:].lower() or "png"
    supported = FigureCanvasBase.get_supported_filetypes()
    if image_format not in supported:
        raise OutputFileError(str(path), f"expected an image suffix ({', '.join('.' + s for s in sorted(supported))}), got .{image_format}")
    return image_format


def save_figure(fig, path: str | Path, *, dpi: int = 100) -> Path:
    """Save ``fig`` as ``path`` in :func:`figure_format` (an existing file is replaced only once the new one is
    complete) and close it; an :class:`~torchspline.io.errors.OutputFileError` naming the path where that fails."""
    import matplotlib.pyplot as plt

    path = Path(path)
    temporary = path.with_name(f".{path.name}.tmp")
    try:
        fig.savefig(temporary, dpi=dpi, format=figure_format(path))
        temporary.replace(path)
    except OSError as error:
        raise OutputFileError(str(path), f"cannot write it ({error.strerror or error})") from None
    finally:
        plt.close(fig)
        temporary.unlink(missing_ok=True)
    return path
