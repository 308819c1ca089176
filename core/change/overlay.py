"""The overlay picture: each colony's outline in both surveys (first dashed, second solid), coloured by
what happened to it, on the first survey's ground plane."""
from __future__ import annotations

from pathlib import Path

COLOURS = {"same": "#7f7f7f", "grow": "#2ca02c", "shrink": "#ff7f0e", "born": "#1f77b4", "dead": "#d62728",
           "fission": "#9467bd", "fusion": "#e377c2"}


def plot_overlay(path: str | Path, outlines_a: dict, outlines_b: dict, transitions: list[dict], unit: str,
                 title: str = "") -> None:
    """outlines_x: {colony id: MultiPolygon}; transitions: {"type", "a": [ids], "b": [ids]}. Writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    fig, ax = plt.subplots(figsize=(12, 8), dpi=110)
    for t in transitions:
        colour = COLOURS.get(t["type"], "k")
        for side, outlines, style, width in (("a", outlines_a, "--", 1.0), ("b", outlines_b, "-", 1.4)):
            for cid in t[side]:
                poly = outlines.get(cid)
                if poly is None:
                    continue
                for part in poly.geoms:
                    for ring in [part.exterior, *part.interiors]:
                        x, y = ring.xy
                        ax.plot(x, y, style, color=colour, linewidth=width)
    ax.set_aspect("equal")
    ax.set_xlabel(f"x ({unit})")
    ax.set_ylabel(f"y ({unit})")
    handles = [Line2D([], [], color=c, label=k) for k, c in COLOURS.items()]
    handles += [Line2D([], [], color="k", linestyle="--", label="first survey"),
                Line2D([], [], color="k", label="second survey")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax.set_title(title or "colony outlines, first survey dashed, second solid")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
