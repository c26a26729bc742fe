"""The plots show what matters (issue 14): the top view's walls are the corridor union's
boundary (a door jamb is drawn, the regions' overlaps are not walls), the vehicle at labelled
times with cell ids, start and goal, paths coloured by time; the coordinates plot masks sigma_d
where it is undefined (no step at t = 0), draws sub-millimetre noise flat, labels the bounds and
keeps its legend outside; the run's tracks in the same style. Read from the figures' artists."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg

from planner.documents.plan_document import PlanDocument
from planner.views.plots import FLAT_BELOW, FLAT_HALF_SPAN, ISO_BELOW, coordinates_figure, plot_plan, top_figure
from runtime.observe.track_plot import Tracks, plot_tracks, tracks_figure


@pytest.fixture(scope="module")
def door(tmp_path_factory) -> PlanDocument:
    from conftest import ROOT

    from planner.api import Planner
    from planner.request.parse import load_request

    result = Planner().plan(load_request(ROOT / "configs" / "scenarios" / "door.toml"))
    return PlanDocument.of(result.plan)


def _by_gid(fig, gid: str) -> list:
    return [a for a in fig.findobj() if getattr(a, "get_gid", lambda: None)() == gid]


def _outside(fig, legend, axes) -> bool:
    """The legend's box overlaps none of the axes' boxes (pixels, after a draw)."""
    FigureCanvasAgg(fig).draw()
    box = legend.get_window_extent()
    return not any(box.overlaps(ax.get_window_extent()) for ax in axes)


def test_top_view_draws_walls_snapshots_ids_start_and_goal(door):
    fig = top_figure(door)
    ax = fig.axes[0]
    walls = np.vstack([line.get_xydata() for line in _by_gid(fig, "wall")])
    def on_wall(x, y):
        return bool(np.any(np.all(np.isclose(walls, (x, y)), axis=1)))
    # the door's jambs are walls; the corners of the middle region inside the rooms are not
    assert on_wall(1.3, -0.15) and on_wall(-1.3, 0.15) and on_wall(5.0, -8.0)
    assert not on_wall(1.3, -4.0) and not on_wall(-1.3, 4.0)
    labels = [t.get_text() for t in _by_gid(fig, "snapshot-label")]
    assert labels[0] == "t = 0.0 s" and labels[-1] == f"t = {door.duration:.1f} s"
    for phase in door.phases[1:]:  # the vehicle drawn where it enters each region
        assert any(abs(float(x.split()[2]) - phase.t0) <= 0.06 for x in labels), (phase, labels)  # labels have 0.1 s
    ids = sorted(int(t.get_text()) for t in _by_gid(fig, "cell-id"))
    assert ids == sorted(list(door.vehicle.ids) * 2)  # at the start and at the end
    legend = ax.get_legend()
    texts = [t.get_text() for t in legend.get_texts()]
    assert {"walls (corridor boundary)", "start (d)", "goal (d)", "powered cell", "unpowered cell"} <= set(texts)
    assert _outside(fig, legend, [ax])
    coloured = [c for c in ax.collections if c.get_array() is not None and len(c.get_array()) > 10]
    assert len(coloured) == len(door.vehicle.ids)  # one path per cell, coloured by time
    t = coloured[0].get_array()
    assert t[0] == pytest.approx(0.0, abs=0.02) and t[-1] == pytest.approx(door.duration, abs=0.02)


def test_coordinates_mask_sigma_d_draw_noise_flat_and_label_bounds(door):
    fig = coordinates_figure(door)
    q = door.samples.coordinates()
    sigma_d = _by_gid(fig, "sigma_d")[0].get_ydata()
    iso = np.abs(q[:, 0] - q[:, 1]) < ISO_BELOW
    assert iso[0] and np.isnan(sigma_d[0])  # the door starts round: sigma_d undefined, not a step from 0
    assert np.array_equal(np.isnan(sigma_d), iso)
    finite = sigma_d[~np.isnan(sigma_d)]
    assert np.abs(np.diff(finite)).max() < 0.05  # continuous where drawn
    by_name = {ax.get_ylabel().split()[0]: ax for ax in fig.axes}
    for name, k in (("sigma_r", 2), ("d1", 4)):  # the door is straight: sub-millimetre / sub-milliradian drift only
        assert np.ptp(q[:, k]) < FLAT_BELOW
        lo, hi = by_name[name].get_ylim()
        assert hi - lo == pytest.approx(2 * FLAT_HALF_SPAN)
        assert _by_gid(fig, f"{name}-flat"), name
    lo, hi = by_name["d2"].get_ylim()
    assert hi - lo > 9.0 and not _by_gid(fig, "d2-flat")  # the real motion keeps its scale
    legend = fig.legends[0]
    texts = [t.get_text() for t in legend.get_texts()]
    assert f"lambda_min = {door.limits.lambda_min:.3f} (cells touch below)" in texts
    assert f"lambda_max = {door.limits.lambda_max:.3f}" in texts
    assert any(x.startswith("sigma_d undefined") for x in texts)
    assert _outside(fig, legend, fig.axes)


def test_plot_files_are_written(door, tmp_path):
    paths = plot_plan(door, tmp_path / "door")
    assert [p.name for p in paths] == ["door_xy.png", "door_coordinates.png", "door_top.png"]
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in paths)


def test_tracks_in_the_same_style(door, tmp_path):
    t = door.samples.times()
    t0 = 1.7e9
    cells = {c: door.samples.position(c) for c in door.vehicle.ids}
    tracks = Tracks(t0, door.duration, {c: t0 + t for c in cells}, {c: p + 0.01 for c, p in cells.items()}, t, cells,
                    door.vehicle.powered, door.vehicle.cell_radius, tuple(r.vertices for r in door.corridor),
                    door.vehicle.links, door.samples.coordinates()[:, 4:6])
    fig = tracks_figure(tracks, "run")
    ax = fig.axes[0]
    walls = np.vstack([line.get_xydata() for line in _by_gid(fig, "wall")])
    assert np.any(np.all(np.isclose(walls, (1.3, -0.15)), axis=1))
    labels = [x.get_text() for x in _by_gid(fig, "snapshot-label")]
    assert labels[0] == "t = 0.0 s" and labels[-1] == f"t = {door.duration:.1f} s"
    assert sorted(int(x.get_text()) for x in _by_gid(fig, "cell-id")) == sorted(list(door.vehicle.ids) * 2)
    texts = [x.get_text() for x in ax.get_legend().get_texts()]
    assert {"walls (corridor boundary)", "desired path", "actual path (motion capture)", "start (d)", "goal (d)"} <= set(texts)
    assert _outside(fig, ax.get_legend(), [ax])
    assert plot_tracks(tracks, tmp_path / "tracks.png").read_bytes()[:4] == b"\x89PNG"


def test_figure_names_do_not_repeat_the_figure():
    """Issue 25: `atugv regions MAP --plot regions` wrote regions_regions.png."""
    from pathlib import Path

    from planner.views.figure_names import figure_path

    assert figure_path("out/depot", "regions") == Path("out/depot_regions.png")
    assert figure_path("regions", "regions") == Path("regions.png")
    assert figure_path("out/depot_regions", "regions") == Path("out/depot_regions.png")
    assert figure_path("out/door", "top") == Path("out/door_top.png")
    assert figure_path("out/regionsx", "regions") == Path("out/regionsx_regions.png")


def test_regions_command_names_its_figure_and_labels_its_axes(tmp_path, capsys):
    from conftest import ROOT

    import atugv_cli
    from planner.configs import config_dir
    from planner.constraints import narrowest_width
    from planner.maps.occupancy import load_any_map
    from planner.maps.regions import corridor_from_map, settings_for
    from planner.model.vehicle import load_vehicle
    from planner.views.plots import regions_figure

    depot = str(ROOT / "configs" / "maps" / "depot.yaml")
    args = ["regions", depot, "--start", "17.0,1.2", "--goal", "19.0,9.2"]
    assert atugv_cli.main([*args, "--plot", str(tmp_path / "regions")]) == 0
    assert atugv_cli.main([*args, "--plot", str(tmp_path / "depot")]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["depot_regions.png", "regions.png"]
    assert f"plot        {tmp_path / 'regions.png'}" in capsys.readouterr().out
    vehicle = load_vehicle("four_cell")
    grid = load_any_map(config_dir() / "maps" / "depot.yaml")
    found = corridor_from_map(grid, (17.0, 1.2), (19.0, 9.2), narrowest_width(vehicle, vehicle.limits.clearance),
                              settings_for(vehicle))
    ax = regions_figure(grid, found).axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (m)", "y (m)")


@pytest.fixture(scope="module")
def two_rooms() -> PlanDocument:
    from conftest import ROOT

    from planner.api import Planner
    from planner.request.parse import load_request

    result = Planner().plan(load_request(ROOT / "configs" / "scenarios" / "two_rooms.toml"))
    return PlanDocument.of(result.plan)


def _index_label_overlaps(fig) -> int:
    from planner.views.plot_style import LABEL_GIDS

    ax = fig.axes[0]
    fig.draw_without_rendering()
    renderer = fig._get_renderer()
    indices = [t for t in ax.texts if t.get_gid() == "region-index"]
    labels = [t for t in ax.texts if t.get_gid() in LABEL_GIDS]
    assert indices and labels
    return sum(a.get_window_extent(renderer).overlaps(b.get_window_extent(renderer)) for a in indices for b in labels)


def test_top_view_time_labels_do_not_hide_region_numbers(door, two_rooms, monkeypatch):
    """Issue 25: in top views the time labels sat on the region numbers (two_rooms: region 2
    under a label where draw_corridor puts it); each number moves inside its region to a free place."""
    import planner.views.plots as plots

    for doc in (door, two_rooms):
        assert _index_label_overlaps(top_figure(doc)) == 0, doc.request
    monkeypatch.setattr(plots, "keep_region_indices_clear", lambda *a, **k: 0)
    assert _index_label_overlaps(top_figure(two_rooms)) >= 1  # where they were: the test sees the overlap
