"""Closed-loop metrics as a registry: nuPlan's closed-loop score (CLS), one module per metric, and your own metrics.

A metric (`Metric`, simeval/metric/base.py) has a `name` and `compute(trace) -> float | None` on the episode's
world-frame `EpisodeTrace` (simeval/metric/trace.py); an optional `role`, `Multiplier()` or `Weighted(weight)`,
puts it into the score (simeval/metric/score.py). Every metric of the registry (simeval/metric/registry.py:
`register`, `names`, the entry-point group `simeval.metrics`, `--metric pkg.mod:factory`) is a field of every
closed-loop episodes.jsonl row and a column of summary.json / summary.csv (its mean where not None). A metric of
your own, in mymetrics.py, run with `simeval highway --model cv --metric mymetrics:MaxSpeed`:

    class MaxSpeed:  # a factory: a Metric, or a callable without arguments that returns one
        name = "max_speed_mps"  # its episodes.jsonl field and summary column
        role = None  # reported only; simeval.metric.Weighted(2.0) or Multiplier() puts it into the score

        def compute(self, trace):  # simeval.metric.EpisodeTrace, world frame; None: undefined for the episode
            return float(abs(trace.ego_speed_mps).max())

nuPlan's metrics, registered here in this order (the score's multipliers, then its weighted metrics):
`no_ego_at_fault_collisions` {0, .5, 1}, `drivable_area_compliance` {0, 1}, `driving_direction_compliance`
{0, .5, 1}, `ego_is_making_progress` {0, 1} multiply; `ego_progress_along_expert_route` (5),
`time_to_collision_within_bound` (5), `speed_limit_compliance` (4), `ego_is_comfortable` (2) are weighted:

    S = prod(multipliers) * (5 progress + 5 ttc + 4 speed + 2 comfort) / 16

A metric that is None is dropped from the product / from numerator and denominator. The open-loop metrics
(minADE_k, minFDE_k, MissRate_k, the nuscenes-devkit's definitions) are simeval/metric/open_loop.py.

The definitions and constants are nuPlan's as its code computes them (nuplan-devkit v1.2); the constant comments
abbreviate its paths: SM = `nuplan/planning/script/config/common/simulation_metric/`,
AG = `.../simulation/metric_aggregator/`, EM = `nuplan/planning/metrics/evaluation_metrics/common/`.
Use: `trace = episode_trace(scenes, dt_s, expert_xy_m, speed_limit_mps)` (one `simeval.scene.Scene` per frame,
the reset scene first), or `trace_from_frames(frames, dt_s, ...)` from one `TraceFrame` per frame (what a
simulator gives cheaply without building Scenes), then `score_episode(trace)` or each module's function.

Deviations simeval must make, each reducing to nuPlan's definition where simeval has the data:

1. No lane polygons (a Scene has lane centrelines and, where its source knows it, each lane's width). A lane's
   polygon is its centreline buffered by half its own width (`Lane.width_m`: highway-env's lanes are 4 m), or by
   LANE_HALF_WIDTH_M = 1.75 m where a source gives none (half nuScenes' typical 3.5 m lane: the nuScenes sources
   give none), with flat ends, intersected with the
   drivable area when the scene has one (nuScenes lanes lie inside it). The lanes are the scene's current,
   outgoing and nearby lanes; pieces with the same token are one lane. For a 3.5 m lane this is the polygon.
2. Lane connectivity: a Scene only knows the current lane's successors, so "ego within one lane" (nuPlan's
   timestamps_in_common_or_connected_route_objs) is: all four box corners in one lane, or each corner in the
   current lane or in one same outgoing lane of it (nuPlan's corner-pair rule for a lane and its successor).
   A corner outside every lane means "not within one lane", as in nuPlan.
3. drivable_area_compliance: nuPlan's "corner in no lane / connector and not in DRIVABLE_AREA" is "corner not
   in the drivable area" (simeval's approximated lanes must not widen the road; nuScenes lanes lie inside the
   drivable area), and nuPlan's "< 0.3 m from the centre lane's polygon" exception is then implied by
   "< 0.3 m from the drivable area". A scene without a drivable area puts every corner at an undefined
   (inf) distance, which nuPlan counts as far.
4. No route roadblocks: the expert route is the expert's world-frame path polyline (its centre positions).
   Progress is the change of the arc-length projection onto it, the path extended straight by 50 m at both
   ends (nuPlan's roadblock baselines run on beyond the expert's first and last pose, so an ego that reverses
   from the start loses progress); each frame is projected onto the part of the path near the previous
   frame's projection (nuPlan searches forward along the route), so a path that passes near itself
   (roundabout, U-turn) does not make it jump. There is no "outside every roadblock, no
   progress" rule: a pose anywhere projects onto the path. The expert's own ratio is 1.
5. No INTERSECTION layer: the time-to-collision track selection's "ego in multiple lanes OR rear axle in an
   intersection" uses only "not within one lane".
6. nuScenes maps have no speed limits: speed_limit_compliance takes a per-frame limit from the caller; a
   missing (None / NaN) limit is no violation, as nuPlan treats a lane without a limit.
7. Reference point: simeval's ego state is the box centre (highway-env's bicycle pivots at half the length;
   there is no rear axle), so the speeds (stopped checks, TTC, speed limit), the heading, the ACTIVE_REAR /
   TTC angles (measured from the centre) and the comfort signals are the centre's. nuPlan's centre
   acceleration is x = a_rear,x + d w^2 + d alpha, y = a_rear,y with d = 1.461 m; its kinematic bicycle sets
   a_rear,y = 0, so nuPlan's simulated lateral acceleration is 0 (a quirk, not a definition). Here d = 0,
   x = the Scene's longitudinal acceleration and y = speed * yaw rate of the centre (the lateral acceleration
   the check is meant to bound); the jerk uses |(x, y)|.
8. Tracks: a Scene gives an agent's speed and heading, not a velocity vector: velocity = speed * heading.
   nuScenes categories map to nuPlan's groups: human.pedestrian.*, vehicle.bicycle, vehicle.motorcycle ->
   VRU (agents); other vehicle.* -> vehicle (agents); everything else (movable_object.*, static_object.*,
   animal, unknown) -> object, which nuPlan treats as static (speed 0, collisions STOPPED_TRACK). Putting
   motorcycles with the VRUs changes no score (both thresholds are 0). An agent without a token gets
   "_<index in scene.agents>" (sources should give tokens: first-collision-per-track needs them).
9. ego_is_comfortable is None (dropped) for an episode of fewer than 4 frames: nuPlan's Savitzky-Golay
   filters (polynomial order 3 for the yaw acceleration) cannot run on fewer samples.
"""
from __future__ import annotations

from simeval.metric import (comfort, drivable_area_compliance, driving_direction_compliance, ego_progress,
                            making_progress, no_at_fault_collisions, speed_limit_compliance, time_to_collision)
from simeval.metric.base import DEFAULT_METRIC_WEIGHT, Metric, MetricResult, Multiplier, Role, Weighted, role_of
from simeval.metric.frames import episode_trace, scene_frame, scene_world_map
from simeval.metric.registry import ENTRY_POINT_GROUP, metrics_for, names, register, registered
from simeval.metric.score import ClosedLoopScore, closed_loop_score, score_episode
from simeval.metric.trace import (EpisodeTrace, PendingFrame, TraceFrame, TrackBoxes, WorldMap, build_frames,
                                  trace_from_frames)

# nuPlan's metrics: a new one is a module with its METRIC and a line here
for _module in (no_at_fault_collisions, drivable_area_compliance, driving_direction_compliance, making_progress,
                ego_progress, time_to_collision, speed_limit_compliance, comfort):
    register(_module.METRIC)

__all__ = ["DEFAULT_METRIC_WEIGHT", "ENTRY_POINT_GROUP", "ClosedLoopScore", "EpisodeTrace", "Metric", "MetricResult",
           "Multiplier", "PendingFrame", "Role", "TraceFrame", "TrackBoxes", "Weighted", "WorldMap", "build_frames",
           "closed_loop_score", "episode_trace", "metrics_for", "names", "register", "registered", "role_of",
           "scene_frame", "scene_world_map", "score_episode", "trace_from_frames"]
