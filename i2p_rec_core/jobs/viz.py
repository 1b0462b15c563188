"""PNG figures a person looks at (matplotlib, Agg backend, written atomically)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..io import atomic_write_bytes

__all__ = ['save_bev_pair', 'save_figure']


def save_figure(fig, path: str | Path) -> None:
    """Save a matplotlib figure as PNG without leaving a half-written file."""
    buf = io.BytesIO()
    fig.savefig(buf, format='png', dpi=110, bbox_inches='tight')
    atomic_write_bytes(path, buf.getvalue())


def save_bev_pair(a: np.ndarray, b: np.ndarray, path: str | Path, titles: tuple[str, str]) -> None:
    """Two BEV images side by side, with metric axes (x right, y forward)."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    for ax, img, title in zip(axes, (a, b), titles):
        ax.imshow(img, cmap='magma', extent=(-25, 25, 0, 50), vmin=0, vmax=1)
        ax.set_title(title)
        ax.set_xlabel('x right [m]')
        ax.set_ylabel('y forward [m]')
    save_figure(fig, path)
    plt.close(fig)
