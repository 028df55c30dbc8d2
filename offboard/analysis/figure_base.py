"""What every analysis figure shares: the run in the title, decimation for drawing, saving.

Figures use matplotlib's object API with the Agg canvas (``Figure`` + ``FigureCanvasAgg``),
so they never touch pyplot's global state or need a display. Long series are decimated for
drawing only (:data:`MAX_POINTS`); every metric is computed on the full data.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from offboard.analysis.metrics import Metrics

__all__ = ["DPI", "MAX_POINTS", "save_figures", "save_png", "thin", "title"]

MAX_POINTS = 20_000  # per line: beyond this a PNG shows nothing more, only draws slower
DPI = 110


def thin(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """Every k-th sample of each array, at most about :data:`MAX_POINTS` of them."""
    n = len(arrays[0])
    step = max(1, n // MAX_POINTS)
    return tuple(a[::step] for a in arrays)


def save_png(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)  # constrained layout: one draw, not two as with "tight"
    return path


def save_figures(out: Path, figures: Iterable[tuple[Figure | None, str]]) -> list[Path]:
    """Save each ``(figure, file name)`` whose figure is not None into ``out``."""
    return [save_png(fig, out / name) for fig, name in figures if fig is not None]


def title(metrics: Metrics, what: str) -> str:
    """``what`` and the run it shows: scenario, seed and shell, in every figure's title."""
    run = ", ".join(x for x in (metrics.scenario or "unknown scenario",
                                f"seed {metrics.seed}" if metrics.seed is not None else "",
                                metrics.shell or "") if x)
    return f"{what} ({run})"
