"""The command line `python -m pwl.raceline` and `plot_raceline`.

Built on `pwl/core/cli.py`'s parser (that module is the shared parser, this one a command).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from pwl.core.cli import Parser
from pwl.core.interfaces import VehicleParams
from pwl.core.outputs import check_distinct, check_output_file, write_outputs
from pwl.core.results import read_yaml
from pwl.core.track import OccupancyMap, TrackError, load_map, read_centerline_csv
from pwl.raceline.cache import check_walls
from pwl.raceline.corridor import validate_centerline
from pwl.raceline.from_map import (centerline_from_map, direction_of_file, infer_direction, loop_direction,
                                   reverse_centerline)
from pwl.raceline.optimizer import RacelineResult, optimize_raceline, write_raceline
from pwl.raceline.options import QP_SOLVERS, RacelineOptions

GRAVITY = 9.81  # m/s^2
SINGLE_TRACK_MU = 1.0489  # envs/config.py VehicleConfig.mu (f1tenth_gym's F1TENTH parameters)


def plot_raceline(result: RacelineResult, path: str | Path, occ: OccupancyMap | None = None) -> None:
    """Bounds, centerline and the raceline coloured by speed, to an image file (Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    fig, ax = plt.subplots(figsize=(9, 9))
    if occ is not None:
        x0, y0, x1, y1 = occ.extent
        ax.imshow(occ.occupied, origin="lower", extent=(x0, x1, y0, y1), cmap="Greys", alpha=0.5)
    left, right = result.corridor.edges()
    if result.bounds != "map":  # with map bounds the walls are the edges
        for edge, label in ((left, "centerline widths"), (right, None)):
            ax.plot(*np.vstack([edge, edge[:1]]).T, color="k", lw=0.8, label=label)
    base = result.corridor.base.pts
    ax.plot(*np.vstack([base, base[:1]]).T, "--", color="0.5", lw=0.8, label="centerline")
    wp = np.vstack([result.waypoints, result.waypoints[:1]])
    segments = np.stack([wp[:-1, :2], wp[1:, :2]], axis=1)
    lines = LineCollection(segments, cmap="viridis", linewidths=2.0, label="raceline")
    lines.set_array(result.waypoints[:, 2])
    ax.add_collection(lines)
    fig.colorbar(lines, ax=ax, shrink=0.7, label="speed (m/s)")
    ax.plot(*wp[0, :2], "o", color="r", label="start")
    ax.set_aspect("equal")
    lo, hi = np.min(np.vstack([left, right]), axis=0), np.max(np.vstack([left, right]), axis=0)
    pad = 0.05 * np.max(hi - lo)
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"lap {result.length:.1f} m, {result.lap_time:.2f} s; integral kappa^2 ds "
                 f"{result.cost_centerline:.2f} -> {result.cost_raceline:.2f} 1/m")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)



def _options(parser: argparse.ArgumentParser) -> None:
    for flags, name, text in ((("--width-car",), "width_car", "car width (m)"),
                              (("--length-car",), "length_car", "car length (m), body centred on the wheelbase"),
                              (("--margin",), "margin", "clearance between the car and the edge (m)"),
                              (("--spacing",), "spacing", "waypoint spacing (m)"),
                              (("--v-max",), "v_max", "top speed (m/s)"),
                              (("--a-lat-max", "--ay-max"), "a_lat_max", "lateral acceleration limit (m/s^2)"),
                              (("--a-long-max", "--ax-max"), "a_long_max", "acceleration limit (m/s^2)"),
                              (("--a-brake-max",), "a_brake_max", "braking limit (m/s^2)")):
        default = getattr(RacelineOptions, name)
        friction = " (or from --mu)" if name.startswith("a_") else ""
        parser.add_argument(*flags, dest=name, type=float, default=None,
                            help=f"{text}, default {default:.3g}{friction}")
    parser.add_argument("--mu", type=float, help="tyre-road friction coefficient: the friction ellipse's lateral "
                        "and braking limits become mu x 9.81 m/s^2, the acceleration limit that or the car's "
                        f"a_max {VehicleParams().max_accel:g} m/s^2, whichever is smaller (the single-track model's "
                        f"mu is {SINGLE_TRACK_MU}); an explicit --a-*-max wins")
    parser.add_argument("--bounds", choices=("map", "csv", "both"),
                        help="lateral bounds from the map's free space, the centerline's widths, "
                             "or both (default: map when --map is given, else csv)")
    parser.add_argument("--qp-solver", choices=QP_SOLVERS, default="piqp", help="QP solver")


def _option_values(args) -> dict:
    """RacelineOptions' values from the command line: given ones, then --mu's friction limits, then defaults."""
    values = {name: getattr(args, name) for name in ("width_car", "length_car", "margin", "spacing", "v_max",
                                                     "a_lat_max", "a_long_max", "a_brake_max")}
    if args.mu is not None:
        if not 0 < args.mu < 10:
            raise ValueError(f"--mu {args.mu:g}: a friction coefficient in (0, 10)")
        grip = args.mu * GRAVITY
        friction = {"a_lat_max": grip, "a_brake_max": grip, "a_long_max": min(grip, VehicleParams().max_accel)}
        values.update({k: v for k, v in friction.items() if values[k] is None})
    values = {k: v for k, v in values.items() if v is not None}
    length = values.get("length_car", RacelineOptions.length_car)
    return {**values, "rear_overhang": max(0.0, 0.5 * (length - VehicleParams().wheelbase))}


def _inputs(args) -> dict[str, Path]:
    """The files -o and --plot must not replace: the centerline CSV, the --map yaml and its image
    (when the yaml names one; a yaml that cannot be read is reported by `load_map` later).
    --direction-from and the map's <name>_raceline.csv are read only for their row order, which the
    new raceline keeps, so writing over them (regenerating a raceline) stays allowed."""
    out = {}
    if args.centerline is not None:
        out["the centerline"] = Path(args.centerline)
    if args.map:
        out["--map"] = Path(args.map)
        try:
            meta = read_yaml(args.map)
        except ValueError:
            meta = None
        image = meta.get("image") if isinstance(meta, dict) else None
        if isinstance(image, str) and image.strip():
            out["the map image"] = Path(args.map).parent / image  # an absolute image path stays as it is
    return out


def _centerline(args) -> tuple[np.ndarray, str, str, OccupancyMap | None]:
    """(centerline, source name, what the direction came from, map)."""
    occ = load_map(args.map) if args.map else None
    if args.centerline is None:
        if args.direction != "auto":
            direction, why = args.direction, "--direction"
        else:
            direction, why = infer_direction(args.map, args.direction_from)
        return centerline_from_map(occ, direction=direction), Path(args.map).name, why, occ
    centerline = validate_centerline(read_centerline_csv(args.centerline), Path(args.centerline).name)
    own = loop_direction(centerline)
    wanted, why = own, f"the row order of {Path(args.centerline).name}"
    if args.direction != "auto":
        wanted, why = args.direction, "--direction"
    elif args.direction_from:
        wanted, why = direction_of_file(args.direction_from), f"the row order of {args.direction_from}"
    if wanted != own:  # drive the other way round: reverse the rows, swap right and left
        centerline = reverse_centerline(centerline)
        why += f" (the centerline's rows run {own}: reversed)"
    return centerline, Path(args.centerline).name, why, occ


def main(argv: list[str] | None = None) -> int:
    parser = Parser(
        prog="python -m pwl.raceline",
        description="Minimum-curvature raceline with speed profile from a centerline CSV "
                    "(x_m, y_m, w_tr_right_m, w_tr_left_m) and/or a ROS map.")
    parser.add_argument("centerline", nargs="?", help="centerline CSV (optional with --map)")
    parser.add_argument("-o", "--output", required=True, help="raceline CSV to write")
    parser.add_argument("--map", help="ROS map yaml: the bounds (its free space), the centerline "
                                      "source if none is given, and the plot background")
    _options(parser)
    parser.add_argument("--direction", choices=("auto", "ccw", "cw"), default="auto",
                        help="driving direction; auto: the centerline's row order, else that of "
                             "--direction-from or of the map's <name>_raceline/_centerline.csv, "
                             "else ccw")
    parser.add_argument("--direction-from", metavar="CSV",
                        help="raceline or centerline CSV whose row order gives the direction")
    parser.add_argument("--plot", help="image file with bounds, centerline and speed-coloured raceline")
    args = parser.parse_args(argv)
    problem = ("give a CENTERLINE csv, or --map to extract one"
               if args.centerline is None and args.map is None else
               f"--bounds {args.bounds} needs --map" if args.bounds in ("map", "both") and not args.map
               else None)
    if problem:
        print(f"pwl.raceline: error: {problem}", file=sys.stderr)
        return 2
    try:  # options and output paths first: a bad one is refused before any work
        opts = RacelineOptions(**_option_values(args), bounds=args.bounds or "auto", qp_solver=args.qp_solver)
        output = check_output_file(args.output, "-o")
        plot = check_output_file(args.plot, "--plot", image=True) if args.plot else None
        check_distinct({"-o": output, "--plot": plot}, _inputs(args))
        centerline, source, why, occ = _centerline(args)
        result = optimize_raceline(centerline, occ, **asdict(opts))
        if occ is not None:
            check_walls(result, source, Path(args.map).name)
        outputs = {output: lambda p: write_raceline(p, result, source)}
        if plot is not None:
            outputs[plot] = lambda p: plot_raceline(result, p, occ)
        write_outputs(outputs)
    except (TrackError, ValueError, OSError) as e:
        print(f"pwl.raceline: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    _report(result, loop_direction(result.waypoints), why)
    print(f"wrote {args.output}")
    return 0


def _report(r: RacelineResult, direction: str, why: str) -> None:
    print(f"direction         {direction} (from {why})")
    print(f"bounds            {r.bounds}")
    print(f"length            {r.length:.2f} m ({len(r.waypoints)} points, {r.options.spacing} m)")
    print(f"int kappa^2 ds    {r.cost_centerline:.3f} -> {r.cost_raceline:.3f} 1/m "
          "(centerline -> raceline)")
    print(f"max |kappa|       {r.max_abs_kappa:.3f} 1/m")
    print(f"min dist to edge  {r.min_edge_distance:.3f} m (clearance {r.options.clearance:.3f} m)")
    if r.min_wall_distance is not None:
        x, y = r.waypoints[r.footprint_at, :2]
        print(f"min dist to walls {r.min_wall_distance:.3f} m (map, reference point)")
        print(f"car body to walls {r.footprint_clearance:.3f} m at ({x:.2f}, {y:.2f}) "
              f"(margin {r.options.margin:.3f} m)")
    print(f"lap time          {r.lap_time:.2f} s (v_max {r.options.v_max} m/s)")
    print(f"runtime           {r.runtime:.2f} s ({r.iterations} QPs)")
