"""The files of ``--plot PREFIX``: ``PREFIX_<figure>.png``, one name rule for every command."""

from __future__ import annotations

from pathlib import Path

PLAN_FIGURES = ("xy", "coordinates", "top")  # atugv plan, atugv plot
REGIONS_FIGURE = "regions"  # atugv regions


def figure_path(prefix: str | Path, figure: str) -> Path:
    """``PREFIX_<figure>.png``; ``PREFIX.png`` when the prefix already ends in the figure's name
    (``--plot regions`` writes ``regions.png``, ``--plot out/depot_regions`` ``out/depot_regions.png``,
    not ``regions_regions.png``)."""
    path = Path(prefix)
    name = path.name
    if name == figure or name.endswith((f"_{figure}", f"-{figure}")):
        return path.with_name(f"{name}.png")
    return path.with_name(f"{name}_{figure}.png")


__all__ = ["PLAN_FIGURES", "REGIONS_FIGURE", "figure_path"]
