"""The lattice planner's parameters (agents/lattice.py): candidate set, collision model, cost weights, and the
options for moving objects, the closed-loop check and racing speed."""
from __future__ import annotations

import math
from typing import Annotated

import pydantic

from pwl.core.interfaces import StrictModel


class LatticeParams(StrictModel):
    """Candidate set, collision model and cost weights of the lattice planner."""

    margin_m: float = pydantic.Field(0.12, ge=0, description="clearance to obstacles below this is a collision")
    wall_margin_m: float = pydantic.Field(0.08, description="clearance to walls below this is a collision")
    cluster_gap_m: float = pydantic.Field(0.15, gt=0, description="hits closer than this (or 3 beam spacings) are one cluster")
    occlusion_jump_m: float = pydantic.Field(0.1, ge=0, description="an obstacle is this much nearer than its neighbours")
    obstacle_extent_m: float = pydantic.Field(0.8, gt=0, description="clusters of hits up to this long are obstacles")
    soft_clearance_m: float = pydantic.Field(0.3, ge=0, description="clearance to obstacles below this costs")
    max_lateral_m: float = pydantic.Field(0.9, gt=0, description="largest lateral target (<= max_offset)")
    targets: int = pydantic.Field(19, ge=1, description="lateral targets in [-max_lateral, max_lateral]")
    transitions: list[float] = [0.8, 1.4, 2.2]  # m of arc length to reach a target
    holds: list[float] = [0.5, 1.5, 1e9]  # m held at the target before returning to 0 (1e9: no return)
    tracking_lookahead_m: float = pydantic.Field(0.8, ge=0, description="clearance of where a Pure Pursuit car "
                                                 "with this lookahead drives (0: of the plan itself)")
    ds: float = pydantic.Field(0.15, gt=0, description="row spacing of the grid in s [m]")
    dl: float = pydantic.Field(0.04, gt=0, description="lateral bin width of the grid [m]")
    lateral_range_m: float = pydantic.Field(2.0, gt=0, description="|l| beyond this is ignored")
    join_m: float = pydantic.Field(1.2, gt=0, description="join consecutive hits closer than this")
    w_collision: float = 1000.0
    w_clearance: float = 4.0
    w_offset: float = 6.0
    w_smooth: float = 20.0
    w_consistency: float = 0.5
    w_switch: float = 5.0  # changing the side of a pass (target sign) costs this
    # moving objects (agents/tracking.py): track the obstacle clusters across scans, plan against where they
    # will be (off by default: the planner of the static-box experiments, unchanged)
    motion: bool = False
    moving_length_m: float = pydantic.Field(0.6, gt=0, le=20, description="a moving object's length along the "
                                            "track (its unseen part, e.g. a car seen from behind)")
    # env.action offsets_speed: the speed levels (of the reference) tried when the full speed's plans collide
    speed_levels: list[Annotated[float, pydantic.Field(gt=0, le=1)]] = [0.8, 0.6, 0.45, 0.3]
    soft_wall_m: float = pydantic.Field(0.0, ge=0, description="beside a moving object, wall clearance below "
                                        "this costs as box clearance does (w_clearance)")
    lateral_spread_mps: float = pydantic.Field(0.0, ge=0, description="a moving object may turn: its lateral "
                                               "extent widened by this x the time until the car meets it")
    # closed-loop check (agents/closed_loop.py): simulate Pure Pursuit on the cheapest plans near a box, take the
    # first whose car clears the box points by closed_loop_margin_m (0 plans: off, the model-only planner)
    closed_loop_checks: int = pydantic.Field(0, ge=0, le=1000, description="plans simulated in cost order near a box")
    closed_loop_margin_m: float = pydantic.Field(0.15, ge=0, le=2, description="the simulated car's clearance to "
                                                 "box points a plan needs")
    closed_loop_trigger_m: float = pydantic.Field(0.6, ge=0, le=10, description="check when the chosen plan's "
                                                  "modelled box clearance is below this")
    closed_loop_dt: float = pydantic.Field(0.02, gt=0, le=0.2, description="the rollouts' time step [s]")
    # behind a mover that drives along the track (faster than 0.25 x the car's reference speed: a car, not a
    # crossing box), no pass is started while the horizon path turns by more than this (None: off): a pass
    # begun where the track bends ends beside the other car in the bend, squeezed against the wall
    pass_max_turn_rad: float | None = pydantic.Field(None, gt=0, le=math.pi)  # a path turns by at most pi
    w_pass: float = pydantic.Field(50.0, ge=0)  # added to a speed level's plan that swerves where passes are off
    w_slow: float = 20.0  # x (1 - speed level): the time a slower plan loses (following is the last resort)
    w_speed_change: float = 2.0  # x |change of the speed level| from the last plan: no dithering
    # racing speed (env.action offsets_speed): each plan is driven at the speed ratio at which its swerve's peak
    # lateral acceleration, 5.77 |change of offset| v^2 / L^2 for a quintic over L m, stays within this; the
    # speed it gives up costs w_slow x (1 - ratio). None: off (plans are driven at the speed levels' ratio)
    swerve_lat_accel_mps2: float | None = pydantic.Field(None, gt=0, le=100)
