"""Mission pictures like the paper's Figs. 11-13: field, obstacles, targets, plans and tracks.

Drawn in the mission's local frame (east right, north up, metres from home, equal aspect),
with matplotlib's object API on the Agg canvas: no display, no pyplot global state, safe to
call from any thread or process. Each vehicle keeps one colour for its planned route (dashed)
and its flown track (solid), as in the paper.

- `plot_mission(mission, path, ...)`: one picture.
- `plot_snapshots(mission, path, snapshots)`: the paper's frames (a), (b), (c)... side by side.
- `draw_mission(ax, mission, ...)`: draw on an existing matplotlib `Axes`.

Routes and tracks are lat/lon arrays shaped (N, 2) or (N, 3) (an altitude column is ignored).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch
from matplotlib.patches import Polygon as PolygonPatch

from ecops.mission import Mission
from ecops.truth import true_positions

__all__ = ["VEHICLE_COLOURS", "Snapshot", "draw_mission", "plot_mission", "plot_snapshots"]

VEHICLE_COLOURS = (
    "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
    "tab:cyan",
)
"""Colour of vehicle i is VEHICLE_COLOURS[i % 8] (the paper's blue and green come first)."""

_FIELD = "goldenrod"
_NOFLY = "firebrick"
_THREAT = "darkorange"
_POPUP = "magenta"
_TARGET = "black"

LatLonArray = npt.ArrayLike


@dataclass(frozen=True)
class Snapshot:
    """One frame of a multi-panel picture (the paper's (a), (b), (c), (d))."""

    label: str
    routes: Mapping[str, LatLonArray] = field(default_factory=dict)
    tracks: Mapping[str, LatLonArray] = field(default_factory=dict)
    visited: Mapping[str, str] = field(default_factory=dict)
    t_s: float | None = None


def plot_mission(
    mission: Mission,
    path: str | os.PathLike[str],
    *,
    routes: Mapping[str, LatLonArray] | None = None,
    tracks: Mapping[str, LatLonArray] | None = None,
    title: str | None = None,
    visited: Mapping[str, str] | None = None,
    t_s: float | None = None,
    size_px: tuple[int, int] = (1200, 1000),
    dpi: int = 100,
) -> None:
    """Write one picture of `mission` to `path` (format from the suffix; PNG is `size_px`).

    `routes`/`tracks` map vehicle id -> lat/lon polyline (planned, flown); `visited` maps
    target id -> id of the vehicle that visited it; `t_s` (mission time) fades pop-up targets
    not yet known and places moving targets where they are then.
    """
    fig = Figure(figsize=(size_px[0] / dpi, size_px[1] / dpi), dpi=dpi, layout="constrained")
    ax = fig.add_subplot()
    draw_mission(ax, mission, routes=routes, tracks=tracks, visited=visited, t_s=t_s)
    ax.set_title(title if title is not None else _default_title(mission, t_s))
    ax.legend(handles=_legend_handles(mission, routes, tracks), loc="upper left",
              bbox_to_anchor=(1.01, 1.0), fontsize="small", frameon=False)
    _save(fig, path)


def plot_snapshots(
    mission: Mission,
    path: str | os.PathLike[str],
    snapshots: Sequence[Snapshot],
    *,
    title: str | None = None,
    columns: int = 2,
    panel_px: tuple[int, int] = (700, 600),
    dpi: int = 100,
) -> None:
    """Write several frames of one mission as a grid of panels, with one shared legend."""
    if not snapshots:
        raise ValueError("plot_snapshots needs at least one snapshot")
    cols = min(columns, len(snapshots))
    rows = math.ceil(len(snapshots) / cols)
    fig = Figure(figsize=(cols * panel_px[0] / dpi + 2.5, rows * panel_px[1] / dpi), dpi=dpi,
                 layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    all_routes: dict[str, LatLonArray] = {}
    all_tracks: dict[str, LatLonArray] = {}
    for ax, snap in zip(axes.flat, snapshots, strict=False):
        draw_mission(ax, mission, routes=snap.routes, tracks=snap.tracks,
                     visited=snap.visited, t_s=snap.t_s)
        ax.set_title(snap.label if snap.t_s is None else f"{snap.label}  t = {snap.t_s:.0f} s")
        all_routes |= dict(snap.routes)
        all_tracks |= dict(snap.tracks)
    for ax in axes.flat[len(snapshots):]:
        ax.set_axis_off()
    fig.suptitle(title if title is not None else _default_title(mission, None))
    fig.legend(handles=_legend_handles(mission, all_routes, all_tracks), loc="outside right upper",
               fontsize="small", frameon=False)
    _save(fig, path)


def draw_mission(
    ax: Axes,
    mission: Mission,
    *,
    routes: Mapping[str, LatLonArray] | None = None,
    tracks: Mapping[str, LatLonArray] | None = None,
    visited: Mapping[str, str] | None = None,
    t_s: float | None = None,
) -> None:
    """Draw the mission world, and routes/tracks if given, on `ax` (x = east m, y = north m)."""
    routes, tracks, visited = routes or {}, tracks or {}, visited or {}
    colours = _colours(mission, routes, tracks)

    fld = _xy(mission.field_ne)
    ax.add_patch(PolygonPatch(fld, closed=True, fill=False, edgecolor=_FIELD, linewidth=2.0,
                              linestyle=":", zorder=1))
    for zone in mission.no_fly:
        xy = _xy(zone.polygon_ne)
        ax.add_patch(PolygonPatch(xy, closed=True, facecolor=_NOFLY, alpha=0.18, zorder=1))
        ax.add_patch(PolygonPatch(xy, closed=True, fill=False, edgecolor=_NOFLY, hatch="///",
                                  linewidth=1.2, zorder=2))
        cx, cy = xy.mean(axis=0)
        ax.annotate(zone.id, (cx, cy), ha="center", va="center", fontsize="small",
                    color=_NOFLY, fontweight="bold", zorder=6)
    for threat in mission.threats:
        c = (threat.center_ne[1], threat.center_ne[0])
        ax.add_patch(Circle(c, threat.radius_m, facecolor=_THREAT, alpha=0.15 + 0.3 *
                            threat.lethality, edgecolor=_THREAT, zorder=1))
        for k, style in ((1, "--"), (2, ":")):
            if threat.sigma_m > 0.0:
                ax.add_patch(Circle(c, threat.radius_m + k * threat.sigma_m, fill=False,
                                    edgecolor=_THREAT, linestyle=style, linewidth=1.0, zorder=1))
        ax.annotate(f"{threat.id}\nP={threat.lethality:g}", c, ha="center", va="center",
                    fontsize="x-small", color="saddlebrown", zorder=6)

    for t in mission.targets:
        known = t_s is None or t.appears_at_s <= t_s
        n, e = t.position_ne if t_s is None else true_positions(mission, t, [t_s])[0]
        by = visited.get(t.id)
        edge = _POPUP if t.is_popup else _TARGET
        alpha = 1.0 if known else 0.35
        face = colours.get(by, "grey") if by is not None else "none"
        ax.add_patch(Circle((e, n), mission.visit_radius_m, facecolor=face, edgecolor=edge,
                            alpha=alpha, linewidth=1.5, zorder=4))
        ax.plot([e], [n], marker="+", markersize=16, markeredgewidth=1.8, color=edge,
                alpha=alpha, zorder=5)
        label = t.id
        if t.is_popup:
            label += f" (pop-up {t.appears_at_s:g} s)"
        if by is not None:
            label += f" \u2713 {by}"
        ax.annotate(label, (e, n), xytext=(8, 8), textcoords="offset points",
                    fontsize="small", color=edge, alpha=alpha, zorder=6)
        if t.velocity_mps != (0.0, 0.0):
            vn, ve = t.velocity_mps
            ax.annotate("", xy=(e + 60.0 * ve, n + 60.0 * vn), xytext=(e, n),
                        arrowprops={"arrowstyle": "->", "color": edge, "alpha": alpha},
                        zorder=5)

    ax.plot([0.0], [0.0], marker="s", markersize=10, color="black", linestyle="none", zorder=6)
    ax.annotate("home", (0.0, 0.0), xytext=(8, -12), textcoords="offset points",
                fontsize="small", zorder=6)
    for v in mission.vehicles:
        colour = colours[v.id]
        e, n = v.start_ne[1], v.start_ne[0]
        ax.add_patch(Circle((e, n), v.min_turn_radius_m, fill=False, edgecolor=colour,
                            linestyle="--", linewidth=1.0, zorder=3))
        ax.plot([e], [n], marker="o", markersize=5, color=colour, zorder=6)
        east_side = e >= 0.0  # label away from home, where the other labels are
        ax.annotate(f"{v.id} {v.start.alt_m:g} m", (e, n), xytext=(10 if east_side else -10, -14),
                    textcoords="offset points", ha="left" if east_side else "right",
                    fontsize="x-small", color=colour, zorder=6)

    extent = [fld]
    for vid, route in routes.items():
        xy = _local(mission, route)
        if len(xy):
            ax.plot(xy[:, 0], xy[:, 1], linestyle="--", linewidth=1.6, color=colours[vid],
                    zorder=7)
            extent.append(xy)
    for vid, track in tracks.items():
        xy = _local(mission, track)
        if len(xy):
            ax.plot(xy[:, 0], xy[:, 1], linestyle="-", linewidth=2.2, color=colours[vid],
                    alpha=0.85, zorder=8)
            _aircraft(ax, xy, colours[vid])
            extent.append(xy)

    pts = np.concatenate(extent)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.05 * float(max(hi - lo)) + 50.0
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("east of home [m]")
    ax.set_ylabel("north of home [m]")
    ax.grid(True, linewidth=0.4, alpha=0.5)


def _aircraft(ax: Axes, xy: npt.NDArray[np.float64], colour: str) -> None:
    """A triangle at the last track point, pointing along the last leg."""
    x, y = xy[-1]
    angle = 0.0
    if len(xy) >= 2:
        dx, dy = xy[-1] - xy[-2]
        if dx or dy:
            angle = math.degrees(math.atan2(dy, dx)) - 90.0  # marker "^" points up (north)
    ax.plot([x], [y], marker=(3, 0, angle), markersize=12, color=colour, zorder=9)


def _colours(
    mission: Mission, routes: Mapping[str, object], tracks: Mapping[str, object]
) -> dict[str, str]:
    colours = {v.id: VEHICLE_COLOURS[v.index % len(VEHICLE_COLOURS)] for v in mission.vehicles}
    for vid in [*routes, *tracks]:  # lines for ids the mission does not know still get one
        colours.setdefault(vid, VEHICLE_COLOURS[len(colours) % len(VEHICLE_COLOURS)])
    return colours


def _legend_handles(
    mission: Mission,
    routes: Mapping[str, object] | None,
    tracks: Mapping[str, object] | None,
) -> list[Line2D | Patch]:
    routes, tracks = routes or {}, tracks or {}
    handles: list[Line2D | Patch] = [
        Line2D([], [], color=_FIELD, linestyle=":", linewidth=2.0, label="operating field"),
        Line2D([], [], color="black", marker="s", linestyle="none", label="home"),
    ]
    if mission.no_fly:
        handles.append(Patch(facecolor=_NOFLY, alpha=0.4, edgecolor=_NOFLY, hatch="///",
                             label="no-fly area"))
    if mission.threats:
        handles.append(Patch(facecolor=_THREAT, alpha=0.4, edgecolor=_THREAT,
                             label="threat (radius, +1\u03c3, +2\u03c3)"))
    handles.append(Line2D([], [], color=_TARGET, marker="+", markersize=12, linestyle="none",
                          label="target"))
    if any(t.is_popup for t in mission.targets):
        handles.append(Line2D([], [], color=_POPUP, marker="+", markersize=12,
                              linestyle="none", label="pop-up target"))
    colours = _colours(mission, routes, tracks)
    for vid, colour in colours.items():
        handles.append(Line2D([], [], color=colour, marker="o", markersize=5,
                              linestyle="none", label=f"{vid} start (hold)"))
        if vid in routes:
            handles.append(Line2D([], [], color=colour, linestyle="--", label=f"{vid} plan"))
        if vid in tracks:
            handles.append(Line2D([], [], color=colour, linestyle="-", linewidth=2.2,
                                  label=f"{vid} flown"))
    return handles


def _default_title(mission: Mission, t_s: float | None) -> str:
    title = mission.name
    if mission.description:
        title += f"\n{mission.description}"
    if t_s is not None:
        title += f"  (t = {t_s:.0f} s)"
    return title


def _xy(ne: Sequence[tuple[float, float]] | npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    arr = np.asarray(ne, dtype=float).reshape(-1, 2)
    return arr[:, ::-1].copy()  # (north, east) -> (x = east, y = north)


def _local(mission: Mission, latlon: LatLonArray) -> npt.NDArray[np.float64]:
    arr = np.asarray(latlon, dtype=float)
    if arr.size == 0:
        return np.empty((0, 2))
    if arr.ndim != 2 or arr.shape[1] < 2:
        raise ValueError(f"expected an (N, 2) lat/lon array, got shape {arr.shape}")
    arr = arr[np.isfinite(arr[:, :2]).all(axis=1)]
    return _xy(mission.frame.to_local(arr[:, 0], arr[:, 1]))


def _save(fig: Figure, path: str | os.PathLike[str]) -> None:
    # Write next to the target and rename: a reader never sees half a picture.
    target = Path(path)
    tmp = target.with_name(f".{target.name}.tmp{target.suffix}")
    try:
        fig.savefig(tmp, dpi=fig.dpi)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m groundstation.plot SCENARIO [-o OUT] [--plan PLAN.json]`: draw a scenario."""
    import argparse
    import json
    import sys

    from ecops.scenario import ScenarioError
    from shared.files import InputFileError, read_input_file, read_scenario

    parser = argparse.ArgumentParser(prog="python -m groundstation.plot",
                                     description="Draw a scenario (and a plan preview) to a file.")
    parser.add_argument("scenario", help="scenario TOML file (SPEC 5.2)")
    parser.add_argument("-o", "--out", help="output picture (.png, .svg, .pdf); "
                        "default: SCENARIO with .png")
    parser.add_argument("--plan", help="plan JSON from `groundstation plan --json` (SPEC 5.3)")
    parser.add_argument("--t-s", type=float, default=None, help="mission time to show")
    args = parser.parse_args(argv)
    try:
        mission, _ = read_scenario(args.scenario)
    except ScenarioError as exc:
        print(exc, file=sys.stderr)
        return 2
    routes: dict[str, LatLonArray] = {}
    title = None
    if args.plan:
        try:
            plan = json.loads(read_input_file(args.plan, limit=64 << 20).decode("utf-8"))
            arrays = {str(k): np.asarray(v, float) for k, v in plan.get("routes", {}).items()}
            if not all(r.ndim == 2 and r.shape[1] == 2 and np.isfinite(r).all()
                       for r in arrays.values()):
                raise ValueError("routes must be [[lat, lon], ...] of finite numbers")
            routes = dict(arrays)
            j = plan.get("objective", {}).get("J")
        except InputFileError as exc:
            print(f"{args.plan}: cannot read: {exc.strerror}", file=sys.stderr)
            return 2
        except (ValueError, AttributeError, TypeError, OverflowError, RecursionError) as exc:
            print(f"{args.plan}: not a plan preview: {exc}", file=sys.stderr)
            return 2
        title = f"{mission.name}: plan"
        if isinstance(j, float | int) and not isinstance(j, bool) and abs(j) < 1e300:
            title += f", J = {j:.1f}"
    out = Path(args.out) if args.out else Path(args.scenario).with_suffix(".png")
    try:
        plot_mission(mission, out, routes=routes, title=title, t_s=args.t_s)
    except (OSError, ValueError) as exc:
        print(f"{out}: {exc}", file=sys.stderr)
        return 2
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
