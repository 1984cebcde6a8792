"""Pictures of the world: the gap set with the collider's cross-section to scale."""
from __future__ import annotations

import numpy as np

from gaprt.contract import COLLIDER_SIZE_M

from .gapset import GapSet


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_gapset(gapset: GapSet, path: str, roll_deg: float = 0.0) -> None:
    """Draw every gap of ``gapset`` (as seen from the start side, y^g right, up up) with the
    collider's 30 x 10 cm cross-section, centred and level, and the 32 gap points. PNG."""
    plt = _plt()
    n = len(gapset.gaps)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.4), squeeze=False)
    c, s = np.cos(np.deg2rad(roll_deg)), np.sin(np.deg2rad(roll_deg))
    rot = np.array([[c, -s], [s, c]])
    wy, wz = COLLIDER_SIZE_M[1], COLLIDER_SIZE_M[2]
    box = np.array([[-wy, -wz], [wy, -wz], [wy, wz], [-wy, wz], [-wy, -wz]]) / 2.0
    for ax, gap in zip(axes[0], gapset.gaps):
        poly = gap.polygon_m @ rot.T
        closed = np.vstack([poly, poly[:1]])
        # plot (y^g, -z^g) in cm so that "up" is up on the page
        ax.fill(closed[:, 0] * 100, -closed[:, 1] * 100, color="#cfe8ff", zorder=1)
        ax.plot(closed[:, 0] * 100, -closed[:, 1] * 100, color="#1f5fa8", lw=1.5, zorder=2)
        pts = gap.edge_points() @ rot.T
        ax.plot(pts[:, 0] * 100, -pts[:, 1] * 100, "o", ms=2.5, color="#1f5fa8", zorder=3)
        ax.plot(box[:, 0] * 100, box[:, 1] * 100, color="#d1495b", lw=1.5, zorder=4)
        ax.set_title(f"{gap.name}\n{gap.area_m2 * 1e4:.0f} cm² ({gap.area_m2 / (wy * wz):.2f}× collider)", fontsize=9)
        ax.set_aspect("equal")
        lim = max(45.0, float(np.abs(poly).max()) * 100 + 5)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.grid(alpha=0.3)
        ax.set_xlabel("cm")
    fig.suptitle(f"gap set '{gapset.name}' (roll {roll_deg:.0f}°; red: collider cross-section 30 × 10 cm, level)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
