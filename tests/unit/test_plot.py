"""Mission pictures: real PNGs of the right size whose pixels change with what they show."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.image import imread

from ecops.mission import Mission
from ecops.scenario import parse_scenario
from groundstation.plot import (
    VEHICLE_COLOURS,
    Snapshot,
    draw_mission,
    main,
    plot_mission,
    plot_snapshots,
)

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


@pytest.fixture(scope="module")
def fig12() -> Mission:
    return parse_scenario((SCENARIOS / "paper-fig12.toml").read_text(), "paper-fig12.toml")


def _route(m: Mission, *ne: tuple[float, float]) -> npt.NDArray[np.float64]:
    pts = np.asarray(ne, float)
    dense = np.concatenate([np.linspace(a, b, 25) for a, b in itertools.pairwise(pts)])
    return m.frame.to_geo(dense)


def _pixels(path: Path) -> npt.NDArray[np.float32]:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return imread(path)


def _count_colour(img: npt.NDArray[np.float32], colour: str, tol: float = 0.04) -> int:
    return int((np.abs(img[..., :3] - np.asarray(to_rgb(colour))) < tol).all(axis=-1).sum())


def test_png_has_the_requested_size(tmp_path: Path, fig12: Mission) -> None:
    out = tmp_path / "a.png"
    plot_mission(fig12, out, size_px=(800, 600))
    assert out.stat().st_size > 10_000
    assert _pixels(out).shape == (600, 800, 4)
    assert [p.name for p in tmp_path.iterdir()] == ["a.png"]  # no temporary left behind


def test_routes_tracks_and_visits_change_the_picture(tmp_path: Path, fig12: Mission) -> None:
    uav1 = fig12.vehicle("uav1")
    route = _route(fig12, uav1.start_ne, (600, -300), fig12.target("t1").position_ne, (0, 0))
    blue = VEHICLE_COLOURS[0]

    plain, planned, flown, done = (tmp_path / f"{n}.png" for n in ("p", "r", "t", "v"))
    plot_mission(fig12, plain)
    plot_mission(fig12, planned, routes={"uav1": route})
    plot_mission(fig12, flown, routes={"uav1": route}, tracks={"uav1": route[:30]})
    plot_mission(fig12, done, routes={"uav1": route}, tracks={"uav1": route[:30]},
                 visited={"t1": "uav1"})
    imgs = [_pixels(p) for p in (plain, planned, flown, done)]
    for a, b in itertools.pairwise(imgs):
        assert a.shape == b.shape and not np.array_equal(a, b)
    blues = [_count_colour(img, blue) for img in imgs]
    # A dashed plan adds some blue, a solid track more, a target filled by uav1 more still.
    assert blues[0] < blues[1] < blues[2] < blues[3]


def test_same_input_same_pixels(tmp_path: Path, fig12: Mission) -> None:
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    plot_mission(fig12, a, title="x", t_s=30.0)
    plot_mission(fig12, b, title="x", t_s=30.0)
    assert np.array_equal(_pixels(a), _pixels(b))


def test_pop_up_fades_until_it_appears(tmp_path: Path, fig12: Mission) -> None:
    before, after = tmp_path / "before.png", tmp_path / "after.png"
    plot_mission(fig12, before, title="", t_s=10.0)
    plot_mission(fig12, after, title="", t_s=200.0)
    magenta = "magenta"
    assert _count_colour(_pixels(before), magenta) < _count_colour(_pixels(after), magenta)


def test_different_scenarios_give_different_pictures(tmp_path: Path) -> None:
    paths = []
    for name in ("paper-fig11", "paper-fig13"):
        m = parse_scenario((SCENARIOS / f"{name}.toml").read_text())
        paths.append(tmp_path / f"{name}.png")
        plot_mission(m, paths[-1], title="same title")
    assert not np.array_equal(_pixels(paths[0]), _pixels(paths[1]))


def test_axes_are_metres_with_equal_aspect(fig12: Mission) -> None:
    fig = Figure(figsize=(8, 5), dpi=100)
    ax = fig.add_subplot()
    far = fig12.frame.to_geo([[3000.0, 2500.0], [3100.0, 2600.0]])  # a track outside the field
    draw_mission(ax, fig12, tracks={"uav2": far})
    fig.draw_without_rendering()
    assert ax.get_aspect() == 1.0
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    assert x0 < -1600 and x1 > 2600 and y0 < -500 and y1 > 3100  # field and the stray track
    box = ax.get_window_extent()
    assert abs((x1 - x0) / (y1 - y0) - box.width / box.height) < 0.02
    assert "east" in ax.get_xlabel() and "north" in ax.get_ylabel()


def test_snapshots_grid(tmp_path: Path, fig12: Mission) -> None:
    uav2 = fig12.vehicle("uav2")
    route = _route(fig12, uav2.start_ne, fig12.target("t2").position_ne, (0, 0))
    out = tmp_path / "frames.png"
    plot_snapshots(fig12, out, [
        Snapshot("(a)", routes={"uav2": route}, t_s=0.0),
        Snapshot("(b)", routes={"uav2": route}, tracks={"uav2": route[:10]}, t_s=60.0),
        Snapshot("(c)", tracks={"uav2": route}, visited={"t2": "uav2"}, t_s=300.0),
    ], panel_px=(400, 350))
    h, w, _ = _pixels(out).shape
    assert (h, w) == (700, 1050)
    with pytest.raises(ValueError):
        plot_snapshots(fig12, tmp_path / "none.png", [])


def test_bad_track_shape_is_refused(tmp_path: Path, fig12: Mission) -> None:
    with pytest.raises(ValueError, match="lat/lon array"):
        plot_mission(fig12, tmp_path / "bad.png", tracks={"uav1": np.zeros(5)})
    assert not list(tmp_path.iterdir())


def test_svg_by_suffix(tmp_path: Path, fig12: Mission) -> None:
    out = tmp_path / "m.svg"
    plot_mission(fig12, out)
    assert out.read_text().lstrip().startswith("<?xml")


def test_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plan = tmp_path / "plan.json"
    plan.write_text('{"scenario": "paper-fig11", "routes": {"uav1": [[37.7418, -92.1430], '
                    '[37.7571, -92.1510]]}, "objective": {"J": 12.5}}')
    out = tmp_path / "fig11.png"
    assert main([str(SCENARIOS / "paper-fig11.toml"), "-o", str(out), "--plan", str(plan)]) == 0
    assert _pixels(out).shape == (1000, 1200, 4)
    capsys.readouterr()

    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n')
    assert main([str(bad), "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert err == f"{bad}: time_limit_s = <missing>: required key is missing\n"
    assert not (tmp_path / "x.png").exists()


@pytest.mark.timeout(60)
def test_command_line_refuses_a_bad_plan_in_one_line(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """A FIFO as --plan hung, deep JSON raised RecursionError, a route of the wrong shape
    failed inside matplotlib."""
    import os

    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    deep = tmp_path / "deep.json"
    deep.write_text('{"routes": ' + "[" * 100_000 + "]" * 100_000 + "}")
    shape = tmp_path / "shape.json"
    shape.write_text('{"routes": {"uav1": [37.74, -92.14, 5.0]}}')
    for plan, needle in ((fifo, "not a regular file"), (deep, "not a plan preview"),
                         (shape, "not a plan preview")):
        out = tmp_path / "x.png"
        assert main([str(SCENARIOS / "paper-fig11.toml"), "-o", str(out), "--plan",
                     str(plan)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"{plan}: ") and needle in err, err
        assert not out.exists()
