"""A top-down picture of a simulated world with the true trajectory and the landmarks."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402

from pipeline.simulation.trajectory import PoseTrack  # noqa: E402
from pipeline.simulation.world import Material, World  # noqa: E402

_FILL = {Material.FACADE: "#9aa4b1", Material.WALL: "#9aa4b1", Material.CAR: "#d9534f", Material.CROWN: "#7fbf7f",
         Material.TRUNK: "#8b5a2b", Material.POLE: "#555555"}
_MARKERS = {"pole": ("o", "#222222"), "trunk": ("^", "#8b5a2b"), "corner": ("s", "#1f77b4")}


def plot_world(world: World, track: PoseTrack, out: str | Path) -> Path:
    """Save a PNG of the world seen from above: structures, landmarks, the route and the true path."""
    out = Path(out)
    fig, ax = plt.subplots(figsize=(10, 7), dpi=110)
    triangles = world.vertices[world.triangles]
    for material, colour in _FILL.items():
        chosen = triangles[world.materials == material]
        if len(chosen):
            ax.add_collection(PolyCollection(chosen[:, :, :2], facecolors=colour, edgecolors="none", alpha=0.6))
    for kind, (marker, colour) in _MARKERS.items():
        xy = np.array([lm.position_xyz[:2] for lm in world.landmarks if lm.kind == kind]).reshape(-1, 2)
        if len(xy):
            ax.scatter(xy[:, 0], xy[:, 1], s=12, marker=marker, c=colour, label=f"{kind}s ({len(xy)})", zorder=3)
    ax.plot(world.route_xy[:, 0], world.route_xy[:, 1], "--", color="#bbbbbb", lw=1, label="route")
    ax.plot(track.positions[:, 0], track.positions[:, 1], color="#e6550d", lw=2, label="true trajectory")
    ax.plot(*track.positions[0, :2], "o", color="#e6550d")
    lo, hi = world.route_xy.min(axis=0) - 25, world.route_xy.max(axis=0) + 25
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"world '{world.name}': {len(world.triangles)} triangles, {len(world.landmarks)} landmarks")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
