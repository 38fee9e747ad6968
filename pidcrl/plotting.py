"""Pictures and curves (matplotlib, Agg back-end)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["save_png"]


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Saves an ``[H, W, 3]`` uint8 (or float in [0, 1]) image as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(path, image)
    return path
