"""The Scene: the one value that crosses every package boundary of simeval.

Everything is in the *agent frame* of the target agent: origin at its current
centre, its heading along +y, left is -x, metres and seconds. Headings inside
the agent frame are counter-clockwise from the agent frame's +x axis, so the
target itself always has heading pi/2. `Pose` is the transform back to the
world frame; `simeval.geometry.world_to_agent` / `agent_to_world` convert.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

HISTORY_HZ = 2.0  # [Hz] sampling rate of past and future positions (nuScenes keyframes)
HISTORY_S = 2.0  # [s] past kept in a Scene (the devkit's AgentBoxesWithFadedHistory default: 4 points at 2 Hz)
FUTURE_S = 6.0  # [s] predicted future (the nuScenes prediction challenge)
FUTURE_STEPS = int(FUTURE_S * HISTORY_HZ)  # 12


def check_shape(name: str, arr: np.ndarray, shape: tuple[int | None, ...]) -> None:
    """Raise ValueError naming `name` unless `arr` has `shape` (None = any length there)."""
    if arr.ndim != len(shape) or not all(s is None or s == a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")


def all_finite(arr: np.ndarray) -> bool:
    """Whether every value of a float array is finite. A finite sum proves it (~2x cheaper than np.isfinite on the
    small arrays of a Scene or a metrics frame, checked at every step of every episode); an overflowing sum of
    finite values falls through to the element-wise test."""
    return math.isfinite(arr.sum()) or bool(np.isfinite(arr).all())


def _as_array(name: str, value, shape: tuple[int | None, ...]) -> np.ndarray:
    """Return `value` as a read-only float64 array of `shape` (None = any) or raise ValueError."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot be read as numbers: {value!r}") from exc
    check_shape(name, arr, shape)
    if not all_finite(arr):
        bad = arr[~np.isfinite(arr)][0]
        raise ValueError(f"{name}: contains a non-finite value ({bad}): {arr.tolist()!r}")
    arr.setflags(write=False)
    return arr


def _finite(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a number, got {value!r}") from exc
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return v


def _positive(name: str, value) -> float:
    v = _finite(name, value)
    if v <= 0:
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    return v


@dataclass(frozen=True)
class Pose:
    """Where the agent frame sits in the world.

    x_m, y_m: [m] the target's centre in the world frame.
    yaw_rad:  [rad] the target's heading in the world frame, counter-clockwise from world +x.
    """

    x_m: float
    y_m: float
    yaw_rad: float

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "yaw_rad"):
            object.__setattr__(self, name, _finite(f"Pose.{name}", getattr(self, name)))


@dataclass(frozen=True)
class TargetAgent:
    """The agent whose future is predicted.

    category:        nuScenes category name, e.g. "vehicle.car".
    speed_mps:       [m/s] current speed.
    accel_mps2:      [m/s^2] current longitudinal acceleration.
    yaw_rate_radps:  [rad/s] current heading change rate, counter-clockwise positive.
    length_m, width_m: [m] box size.
    past_xy:         (T, 2) [m], agent frame, oldest first, at 2 Hz; the current
                     position (0, 0) is omitted. T = 4 for a full 2 s history, fewer
                     for an agent seen for less time, 0 for a new one.
    past_yaw_rad:    (T,) [rad], agent frame headings matching past_xy.
    """

    category: str
    speed_mps: float
    accel_mps2: float
    yaw_rate_radps: float
    length_m: float
    width_m: float
    past_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    past_yaw_rad: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.category, str) or not self.category:
            raise ValueError(f"TargetAgent.category: expected a non-empty string, got {self.category!r}")
        for name in ("speed_mps", "accel_mps2", "yaw_rate_radps"):
            object.__setattr__(self, name, _finite(f"TargetAgent.{name}", getattr(self, name)))
        for name in ("length_m", "width_m"):
            object.__setattr__(self, name, _positive(f"TargetAgent.{name}", getattr(self, name)))
        past = _as_array("TargetAgent.past_xy", self.past_xy, (None, 2))
        object.__setattr__(self, "past_xy", past)
        yaws = self.past_yaw_rad
        if yaws is None:
            yaws = np.full(len(past), np.pi / 2)
        object.__setattr__(self, "past_yaw_rad", _as_array("TargetAgent.past_yaw_rad", yaws, (len(past),)))

    @property
    def state_vector(self) -> np.ndarray:
        """(3,) float32: speed [m/s], acceleration [m/s^2], yaw rate [rad/s] -- CoverNet's agent state."""
        return np.array([self.speed_mps, self.accel_mps2, self.yaw_rate_radps], dtype=np.float32)


@dataclass(frozen=True)
class Lane:
    """A lane centreline in the direction of travel.

    token:  id of the lane in its source (nuScenes lane / lane connector token, highway-env edge).
    points: (N >= 2, 2) [m], agent frame, in driving order.
    yaw_rad: (N,) [rad], agent frame, the lane heading at each point (the devkit's
            discretized lane poses, which the raster colours by), or None: the
            raster then uses the direction of each segment.
    piece_starts: indices into points where each further map lane begins when
            this lane joins several in driving order (an outgoing lane: a lane
            connector and the lane after it), increasing, every piece at least
            2 points; () for one map lane. The prompts describe each piece as a
            lane of its own (`pieces`).
    width_m: [m] the lane's width where its source knows it (highway-env's lanes: 4 m), or None: the closed-loop
            metrics then take nuScenes' typical 3.5 m (simeval/metric/__init__.py, deviation 1).
    """

    token: str
    points: np.ndarray
    yaw_rad: np.ndarray | None = None
    piece_starts: tuple[int, ...] = ()
    width_m: float | None = None

    def __post_init__(self) -> None:
        pts = _as_array(f"Lane({self.token!r}).points", self.points, (None, 2))
        if len(pts) < 2:
            raise ValueError(f"Lane({self.token!r}).points: a lane needs at least 2 points, got {len(pts)}: {pts.tolist()!r}")
        object.__setattr__(self, "points", pts)
        if self.yaw_rad is not None:
            object.__setattr__(self, "yaw_rad", _as_array(f"Lane({self.token!r}).yaw_rad", self.yaw_rad, (len(pts),)))
        starts = self.piece_starts
        indices = isinstance(starts, (tuple, list)) and all(isinstance(k, (int, np.integer)) for k in starts)
        bounds = (0, *starts, len(pts)) if indices else ()
        if not indices or any(b - a < 2 for a, b in zip(bounds, bounds[1:])):
            raise ValueError(f"Lane({self.token!r}).piece_starts: expected increasing point indices leaving every "
                             f"piece of the {len(pts)} points at least 2, got {starts!r}")
        object.__setattr__(self, "piece_starts", tuple(int(k) for k in starts))
        if self.width_m is not None:
            width = float(self.width_m)
            if not (math.isfinite(width) and width > 0):
                raise ValueError(f"Lane({self.token!r}).width_m: expected a positive width [m] or None, got {self.width_m!r}")
            object.__setattr__(self, "width_m", width)

    @property
    def pieces(self) -> tuple[np.ndarray, ...]:
        """The map lanes this lane joins, in driving order: (N_k >= 2, 2) [m] runs of `points` split at piece_starts."""
        return tuple(np.split(self.points, self.piece_starts))


@dataclass(frozen=True)
class OtherAgent:
    """Another road user, drawn as a box with faded history.

    category:       nuScenes category name ("vehicle.truck", "human.pedestrian.adult", ...).
    xy:             (2,) [m], agent frame, box centre now.
    yaw_rad:        [rad], agent frame heading now.
    length_m, width_m: [m] box size.
    past_xy:        (T, 2) [m], agent frame, oldest first at 2 Hz, current omitted.
    past_yaw_rad:   (T,) [rad], agent frame.
    speed_mps:      [m/s] current speed (0 when unknown).
    token:          id in its source (nuScenes instance token, highway-env vehicle index).
    """

    category: str
    xy: np.ndarray
    yaw_rad: float
    length_m: float
    width_m: float
    past_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    past_yaw_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    speed_mps: float = 0.0
    token: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.category, str) or not self.category:
            raise ValueError(f"OtherAgent.category: expected a non-empty string, got {self.category!r}")
        object.__setattr__(self, "xy", _as_array(f"OtherAgent({self.token!r}).xy", self.xy, (2,)))
        object.__setattr__(self, "yaw_rad", _finite(f"OtherAgent({self.token!r}).yaw_rad", self.yaw_rad))
        object.__setattr__(self, "speed_mps", _finite(f"OtherAgent({self.token!r}).speed_mps", self.speed_mps))
        for name in ("length_m", "width_m"):
            object.__setattr__(self, name, _positive(f"OtherAgent({self.token!r}).{name}", getattr(self, name)))
        past = _as_array(f"OtherAgent({self.token!r}).past_xy", self.past_xy, (None, 2))
        object.__setattr__(self, "past_xy", past)
        object.__setattr__(self, "past_yaw_rad", _as_array(f"OtherAgent({self.token!r}).past_yaw_rad", self.past_yaw_rad, (len(past),)))


def _polygons(name: str, value) -> tuple[np.ndarray, ...]:
    out = []
    for i, poly in enumerate(value):
        arr = _as_array(f"{name}[{i}]", poly, (None, 2))
        if len(arr) < 3:
            raise ValueError(f"{name}[{i}]: a polygon needs at least 3 points, got {len(arr)}: {arr.tolist()!r}")
        out.append(arr)
    return tuple(out)


@dataclass(frozen=True)
class MapLayers:
    """Map polygons around the agent, each an exterior ring (N >= 3, 2) [m] in the agent frame.

    drivable_area, ped_crossings, walkways: polygons.
    stop_lines: polygons (nuScenes stores stop lines as areas).
    drivable_holes: interior rings cut out of the drivable area (islands, medians).
    """

    drivable_area: tuple[np.ndarray, ...] = ()
    ped_crossings: tuple[np.ndarray, ...] = ()
    walkways: tuple[np.ndarray, ...] = ()
    stop_lines: tuple[np.ndarray, ...] = ()
    drivable_holes: tuple[np.ndarray, ...] = ()

    def __post_init__(self) -> None:
        for name in ("drivable_area", "ped_crossings", "walkways", "stop_lines", "drivable_holes"):
            object.__setattr__(self, name, _polygons(f"MapLayers.{name}", getattr(self, name)))


@dataclass(frozen=True)
class Scene:
    """One prediction sample: the target agent, its lanes, other agents and the map, in the agent frame.

    target:          the agent to predict.
    pose:            transform from the agent frame back to the world frame.
    current_lane:    the lane the target drives on, or None when there is none (off the map).
    outgoing_lanes:  lanes the target can continue onto after current_lane.
    nearby_lanes:    every lane within the raster window (current and outgoing included).
    agents:          other road users.
    map:             map polygons.
    future_xy:       (12, 2) [m], agent frame, ground-truth future at 2 Hz (0.5 s .. 6 s), or None.
    instance_token, sample_token: ids in the source (nuScenes tokens; "" elsewhere).
    target_index:    where the target sits among `agents` in the source's annotation order
                     (the devkit raster draws boxes in that order, later ones on top), or
                     None: after all of them.
    """

    target: TargetAgent
    pose: Pose
    current_lane: Lane | None = None
    outgoing_lanes: tuple[Lane, ...] = ()
    nearby_lanes: tuple[Lane, ...] = ()
    agents: tuple[OtherAgent, ...] = ()
    map: MapLayers = field(default_factory=MapLayers)
    future_xy: np.ndarray | None = None
    instance_token: str = ""
    sample_token: str = ""
    target_index: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.target, TargetAgent):
            raise ValueError(f"Scene.target: expected a TargetAgent, got {type(self.target).__name__}")
        if not isinstance(self.pose, Pose):
            raise ValueError(f"Scene.pose: expected a Pose, got {type(self.pose).__name__}")
        if self.current_lane is not None and not isinstance(self.current_lane, Lane):
            raise ValueError(f"Scene.current_lane: expected a Lane or None, got {type(self.current_lane).__name__}")
        for name, kind in (("outgoing_lanes", Lane), ("nearby_lanes", Lane), ("agents", OtherAgent)):
            items = tuple(getattr(self, name))
            for i, item in enumerate(items):
                if not isinstance(item, kind):
                    raise ValueError(f"Scene.{name}[{i}]: expected a {kind.__name__}, got {type(item).__name__}")
            object.__setattr__(self, name, items)
        if self.future_xy is not None:
            object.__setattr__(self, "future_xy", _as_array("Scene.future_xy", self.future_xy, (FUTURE_STEPS, 2)))
        if self.target_index is not None and not (isinstance(self.target_index, (int, np.integer))
                                                  and 0 <= self.target_index <= len(self.agents)):
            raise ValueError(f"Scene.target_index: expected None or an integer in 0..{len(self.agents)}, got {self.target_index!r}")

    @property
    def token(self) -> str:
        """The nuScenes prediction token `instance_sample` ("" when the source has none)."""
        return f"{self.instance_token}_{self.sample_token}" if self.instance_token else ""
