"""PredictorPolicy: plan + LQR tracker against highway-env's own kinematic vehicle, lane following and lane changes
in real envs at 10 Hz, and the mode selection strategies (argmax, hysteresis, expected, safe)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from predictors.lane import LaneConstantVelocity
from simeval.predictor import Prediction, Predictor, make as create
from simeval.app.policy import (EgoState, PredictorPolicy, expected_trajectory, hysteresis_mode, meta_action,
                               plan_cost, safe_mode, trajectory_speed_mps)
from scenarios.highway import SceneTracker, make_env
from scenarios.highway.scene import hw_to_world_yaw
from simeval.app.episodes import drive_highway
from simeval.dynamics import action_to_controls, bicycle_step
from simeval.geometry import world_to_agent
from simeval.scene import FUTURE_STEPS, MapLayers, OtherAgent, Pose, Scene, TargetAgent
from simeval.tracking import CONTROL_DT_S, plan_from_trajectory, track

T12 = np.arange(1, FUTURE_STEPS + 1) * 0.5


class LeftLaneChange(Predictor):
    """Test predictor: always a smooth 4 m move to the left (one highway-env lane) by 6 s, at the current speed."""

    name = "left-lane-change"

    def predict(self, scenes):
        u = T12 / 6.0
        return [Prediction(np.stack([-4.0 * (3 * u**2 - 2 * u**3), s.target.speed_mps * T12], axis=1)[None], np.ones(1))
                for s in scenes]


def _arc(radius_m: float, speed_mps: float, left: bool) -> np.ndarray:
    """(12, 2) agent-frame points on a circle of `radius_m` tangent to +y at the origin."""
    theta = speed_mps * T12 / radius_m
    x = radius_m * (1 - np.cos(theta))
    return np.stack([-x if left else x, radius_m * np.sin(theta)], axis=1)


def _alone(env_name: str, seed: int):
    env = make_env(env_name)
    env.reset(seed=seed)
    env.unwrapped.road.vehicles = [env.unwrapped.vehicle]  # alone on the road: only the tracking matters
    return env


class _Recorder:
    """Wraps a policy (a simeval.policy.Policy itself); records the ego's lateral offset [m] and heading error [rad]
    to its lane before each step."""

    def __init__(self, policy, env):
        self.policy, self.env, self.offsets, self.heading_errors, self.lanes = policy, env, [], [], []
        self.name, self.predictor = policy.name, policy.predictor

    @property
    def replans_next(self):
        return self.policy.replans_next

    def reset(self):
        self.policy.reset()

    def act(self, scene, prediction=None):
        v = self.env.unwrapped.vehicle
        s, lat = v.lane.local_coordinates(v.position)
        self.offsets.append(float(lat))
        self.heading_errors.append(float(math.remainder(v.heading - v.lane.heading_at(s), 2 * math.pi)))
        self.lanes.append(v.lane_index)
        return self.policy.act(scene, prediction)


def test_straight_trajectory_needs_no_steering_nor_throttle():
    traj = np.stack([np.zeros(12), T12 * 20.0], axis=1)
    plan = plan_from_trajectory(traj, Pose(3.0, 4.0, 0.3), 20.0)
    accel, steering = track(plan, 0.0, 3.0, 4.0, 0.3, 20.0, 0.0, 5.0)
    assert accel == pytest.approx(0.0, abs=1e-9) and steering == pytest.approx(0.0, abs=1e-9)
    assert trajectory_speed_mps(traj) == pytest.approx(20.0)


@pytest.mark.parametrize("left", [True, False])
def test_tracked_arc_gives_the_arc_yaw_rate_in_highway_env(left):
    """Tracking an arc of radius R with highway-env's own Vehicle at 10 Hz: it turns at v / R, in the arc's direction."""
    from highway_env.vehicle.kinematics import Vehicle

    radius, speed = 60.0, 15.0
    v = Vehicle(None, [0.0, 0.0], heading=0.0, speed=speed)
    plan = plan_from_trajectory(_arc(radius, speed, left), Pose(0.0, 0.0, 0.0), speed)  # world = highway-env x, -y
    steering = 0.0
    for k in range(30):
        x, y, yaw = float(v.position[0]), -float(v.position[1]), float(hw_to_world_yaw(v.heading))
        accel, steering = track(plan, 0.1 * k, x, y, yaw, float(v.speed), steering, float(v.LENGTH))
        v.act({"acceleration": accel, "steering": -steering})  # highway-env steers clockwise-positive
        before = v.heading
        v.step(0.1)
    yaw_rate_ccw = -(v.heading - before) / 0.1
    assert (steering > 0) == left
    assert yaw_rate_ccw == pytest.approx((1 if left else -1) * speed / radius, rel=0.03)


@pytest.mark.parametrize("traj_x, speed, expected", [(-3.5, 20.0, "LANE_LEFT"), (3.5, 20.0, "LANE_RIGHT"),
                                                      (0.0, 15.0, "FASTER"), (0.0, 25.0, "SLOWER"), (0.0, 20.0, "IDLE")])
def test_meta_action_mapping(traj_x, speed, expected):
    traj = np.stack([traj_x * np.minimum(T12 / 3.0, 1.0), 20.0 * T12], axis=1)
    assert meta_action(traj, speed) == expected


@pytest.mark.parametrize("env_name", ["racetrack-v0", "roundabout-v0"])
def test_lane_following_policy_stays_on_curved_roads(env_name):
    """End to end: the Scene frame, the plan, the tracker and highway-env's steering sign agree, on curved lanes."""
    env = _alone(env_name, 3)
    metrics = drive_highway(env, PredictorPolicy(LaneConstantVelocity()), max_steps=150)  # 15 s at 10 Hz
    assert metrics.drivable_area_compliance
    assert metrics.progress_m > 50.0


def test_lane_follower_keeps_the_lane_centre_for_20_s_on_the_highway():
    env = _alone("highway-fast-v0", 0)
    ego = env.unwrapped.vehicle
    s, _ = ego.lane.local_coordinates(ego.position)
    ego.position = ego.lane.position(s, 1.0)  # start 1 m off the centre, 0.05 rad off the lane heading
    ego.heading = ego.lane.heading_at(s) + 0.05
    rec = _Recorder(PredictorPolicy(LaneConstantVelocity()), env)
    metrics = drive_highway(env, rec, max_steps=200)
    assert metrics.steps == 200 and not metrics.collision
    assert metrics.drivable_area_compliance
    # the predictor brings the offset back over 2 s from each replan; settled after 5 s, centred in the last 5 s
    assert np.max(np.abs(rec.offsets[50:])) < 0.5
    assert np.max(np.abs(rec.offsets[-50:])) < 0.1


def test_a_lane_change_plan_ends_in_the_target_lane():
    env = _alone("highway-fast-v0", 0)
    u = env.unwrapped
    ego = u.vehicle
    start = ego.lane_index[:2] + (1,)  # the middle lane, so there is a lane to the left
    lane = u.road.network.get_lane(start)
    s, _ = lane.local_coordinates(ego.position)
    ego.position, ego.heading = lane.position(s, 0.0), lane.heading_at(s)
    ego.on_state_update()
    # one plan, made at the start and tracked for 8 s (replanning would move the target lane each time)
    rec = _Recorder(PredictorPolicy(LeftLaneChange(), replan_hz=1 / 8), env)
    metrics = drive_highway(env, rec, max_steps=81)
    assert metrics.drivable_area_compliance and not metrics.collision
    assert rec.lanes[0][2] == 1 and rec.lanes[-1][2] == 0  # moved one lane to the left
    assert abs(rec.offsets[-1]) < 0.3  # inside the target lane, near its centre
    assert np.max(np.abs(rec.heading_errors[-10:])) < 0.05
    # highway-env's lateral coordinate points right: no overshoot past the target lane's centre to the left
    assert min(o for o, ln in zip(rec.offsets, rec.lanes) if ln[2] == 0) > -0.3


def test_policy_actions_are_in_the_continuous_action_space():
    env = make_env("highway-fast-v0")
    env.reset(seed=0)
    tracker = SceneTracker(env)
    tracker.observe()
    scene: Scene = tracker.scene()
    policy = PredictorPolicy(create("cv"))
    action = policy.act(scene)
    assert action.dtype == np.float32 and env.action_space.contains(action)
    assert np.allclose(action, 0.0, atol=1e-6)  # constant velocity at the current speed: no throttle, no steering
    meta = PredictorPolicy(create("cv"), meta_actions={"IDLE": 1, "FASTER": 3})
    assert meta.act(scene) == 1


def test_meta_actions_are_decided_at_replanning_steps_and_idle_between():
    class Faster(Predictor):
        name = "faster"

        def predict(self, scenes):
            return [Prediction(np.stack([np.zeros(12), (s.target.speed_mps + 5.0) * T12], 1)[None], np.ones(1))
                    for s in scenes]

    env = make_env("highway-fast-v0", action="meta")
    env.reset(seed=0)
    tracker = SceneTracker(env)
    tracker.observe()
    scene = tracker.scene()
    policy = PredictorPolicy(Faster(), meta_actions={"IDLE": 1, "FASTER": 3})
    assert [policy.act(scene) for _ in range(10)] == [3, 1, 1, 1, 1, 3, 1, 1, 1, 1]


def test_policy_replans_at_its_rate_and_reset_starts_over():
    class Counting(Predictor):
        name = "counting"
        calls = 0

        def predict(self, scenes):
            Counting.calls += 1
            return create("cv").predict(scenes)

    env = make_env("highway-fast-v0")
    env.reset(seed=0)
    tracker = SceneTracker(env)
    tracker.observe()
    scene = tracker.scene()
    policy = PredictorPolicy(Counting(), replan_hz=2.0)
    first = [policy.act(scene) for _ in range(10)]  # 1 s at 10 Hz: replans at steps 0 and 5
    assert Counting.calls == 2 and policy.replans == 2
    policy.reset()
    assert policy.plan is None and policy.replans == 0
    assert np.array_equal(policy.act(scene), first[0])
    with pytest.raises(ValueError, match="replan_hz"):
        PredictorPolicy(Counting(), replan_hz=3.0)  # 10 / 3 is not a whole number of steps
    with pytest.raises(ValueError, match="select"):
        PredictorPolicy(Counting(), select="best")


# ---------------------------------------------------------------- mode selection


def _two_lane_scene(agents=(), speed=20.0):
    """Ego at 20 m/s in the right lane of a straight two-lane road (lanes 4 m wide; the left lane at x = -4)."""
    road = np.array([(-6.0, -20.0), (2.0, -20.0), (2.0, 200.0), (-6.0, 200.0)])
    return Scene(target=TargetAgent("vehicle.car", speed, 0.0, 0.0, 5.0, 2.0), pose=Pose(0.0, 0.0, math.pi / 2),
                 agents=tuple(agents), map=MapLayers(drivable_area=(road,)))


def _modes(speed=20.0):
    """(straight on at `speed`, a 3 s lane change to the left at `speed`)."""
    w = np.minimum(T12 / 3.0, 1.0)
    straight = np.stack([np.zeros(12), speed * T12], axis=1)
    left = np.stack([-4.0 * (3 * w**2 - 2 * w**3), speed * T12], axis=1)
    return straight, left


def test_safe_overrides_an_argmax_mode_that_drives_into_a_stopped_car():
    straight, left = _modes()
    stopped = OtherAgent("vehicle.car", (0.0, 60.0), math.pi / 2, 5.0, 2.0, speed_mps=0.0, token="stopped")
    scene = _two_lane_scene([stopped])
    prediction = Prediction(np.stack([straight, left]), np.array([0.7, 0.3]))
    assert plan_cost(scene, straight) > plan_cost(scene, left) == 0
    assert safe_mode(scene, prediction) == 1

    class Fixed(Predictor):
        name = "fixed"

        def predict(self, scenes):
            return [prediction for _ in scenes]

    argmax, safe = PredictorPolicy(Fixed()), PredictorPolicy(Fixed(), select="safe")
    argmax.act(scene), safe.act(scene)
    assert argmax.overrides == 0 and safe.overrides == 1 and safe.override_share == 1.0
    assert np.allclose(safe.trajectory(_two_lane_scene([stopped])), left)
    # without the stopped car both modes are safe: the more probable one wins
    assert safe_mode(_two_lane_scene(), prediction) == 0
    # a mode that leaves the road costs too
    off = np.stack([4.0 * np.minimum(T12 / 3.0, 1.0), 20.0 * T12], axis=1)
    assert plan_cost(_two_lane_scene(), off) > 0


def test_hysteresis_keeps_the_current_mode_until_another_beats_it_by_the_margin():
    straight, left = _modes()
    both = np.stack([straight, left])
    assert hysteresis_mode(Prediction(both, np.array([0.45, 0.55])), None) == 1  # no plan yet: the arg-max
    assert hysteresis_mode(Prediction(both, np.array([0.45, 0.55])), straight) == 0  # 0.55 < 0.45 + 0.1: keep
    assert hysteresis_mode(Prediction(both, np.array([0.35, 0.65])), straight) == 1  # beaten by the margin
    far = straight + np.array([10.0, 0.0])
    assert hysteresis_mode(Prediction(both, np.array([0.45, 0.55])), far) == 1  # no mode continues it


def test_expected_is_the_weighted_mean_of_the_top_k_modes():
    straight, left = _modes()
    third = straight + np.array([3.0, 0.0])
    prediction = Prediction(np.stack([straight, left, third]), np.array([0.5, 0.3, 0.2]))
    np.testing.assert_allclose(expected_trajectory(prediction, k=2), (0.5 * straight + 0.3 * left) / 0.8)
    np.testing.assert_allclose(expected_trajectory(prediction, k=1), straight)


def test_between_replans_an_ego_state_drives_exactly_as_the_scene():
    """`replans_next` tells when `act` needs a Scene; between replans the EgoState gives the very same actions."""
    runs = []
    for light in (False, True):
        env = make_env("highway-fast-v0")
        env.reset(seed=1)
        tracker = SceneTracker(env)
        tracker.observe()
        policy = PredictorPolicy(LeftLaneChange())
        actions, replans = [], []
        for _ in range(12):
            replans.append(policy.replans_next)
            scene = tracker.scene()
            actions.append(policy.act(EgoState.of(scene) if light and not policy.replans_next else scene))
            env.step(actions[-1])
            tracker.observe()
        runs.append((np.array(actions), replans))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1] == [True, False, False, False, False] * 2 + [True, False]
    ego = EgoState.of(scene)
    assert (ego.pose, ego.speed_mps, ego.length_m) == (scene.pose, scene.target.speed_mps, scene.target.length_m)
    policy.reset()
    with pytest.raises(ValueError, match="needs a Scene"):
        policy.act(ego)  # the first step replans
    with pytest.raises(ValueError, match="length_m"):
        EgoState(ego.pose, 10.0, 0.0, 0.0)


def test_the_lqr_tracker_needs_the_vehicle_state():
    from predictors.physics import ConstantVelocityHeading

    with pytest.raises(ValueError, match="lqr tracker needs vehicle_state"):
        PredictorPolicy(ConstantVelocityHeading(), tracker="lqr")
    with pytest.raises(ValueError, match="unknown tracker 'pid'"):
        PredictorPolicy(ConstantVelocityHeading(), tracker="pid")


class CircleLane(Predictor):
    """Test predictor: the centreline of a world-frame lane, a circle of `radius_m` about (0, radius_m) through the
    origin (left turn; math.inf: the x axis), driven from the ego's nearest point on it at `speed_mps`."""

    name = "circle-lane"

    def __init__(self, radius_m: float, speed_mps: float) -> None:
        self.radius_m, self.speed_mps = radius_m, speed_mps

    def points_world(self, x_m: float, y_m: float, times_s) -> np.ndarray:
        s = self.speed_mps * np.asarray(times_s)
        if math.isinf(self.radius_m):
            return np.stack([x_m + s, np.zeros_like(s)], axis=1)
        r = self.radius_m
        angle = math.atan2(x_m, r - y_m) + s / r  # 0 at the origin, counter-clockwise
        return np.stack([r * np.sin(angle), r - r * np.cos(angle)], axis=1)

    def predict(self, scenes):
        return [Prediction(world_to_agent(self.points_world(s.pose.x_m, s.pose.y_m, T12), s.pose)[None], np.ones(1))
                for s in scenes]


def _lane_offsets(radius_m: float, replan_hz: float, speed_mps: float = 3.0, seconds: float = 8.0,
                  offset_m: float = 0.1, heading_rad: float = 0.05) -> np.ndarray:
    """(steps,) [m] the distance to the lane of CircleLane followed by a PredictorPolicy replanning at `replan_hz`,
    on simeval's bicycle at 10 Hz, from `offset_m` right of the lane with a `heading_rad` heading error (left)."""
    lane = CircleLane(radius_m, speed_mps)
    policy = PredictorPolicy(lane, replan_hz=replan_hz)
    length, x, y, yaw, v, yaw_rate = 4.5, 0.0, -offset_m, heading_rad, speed_mps, 0.0
    offsets = []
    for _ in range(int(round(seconds / CONTROL_DT_S))):
        scene = Scene(target=TargetAgent("vehicle.car", v, 0.0, yaw_rate, length, 1.9), pose=Pose(x, y, yaw))
        accel, steering = action_to_controls(policy.act(scene))
        x, y, new_yaw, v = bicycle_step(x, y, yaw, v, accel, steering, length, CONTROL_DT_S)
        yaw, yaw_rate = new_yaw, (new_yaw - yaw) / CONTROL_DT_S
        offsets.append(abs(y) if math.isinf(radius_m) else abs(math.hypot(x, y - radius_m) - radius_m))
    return np.array(offsets)


@pytest.mark.parametrize("radius_m", [math.inf, 25.0])
def test_a_slow_lane_is_followed_as_closely_replanning_at_10_hz_as_at_2_hz(radius_m):
    """A plan made at every step starts at the ego's body heading, moving as the car does on the plan's own initial
    curvature: a plan that started in the ego's current course (which the last steering angle's slip turns) fed the
    steering back into the next plan, and at 3 m/s the ego turned off the lane within 2 s."""
    for replan_hz in (2.0, 10.0):  # before, 2.7 m off at 2 Hz, 9.8 m at 10 Hz
        offsets = _lane_offsets(radius_m, replan_hz)
        assert offsets.max() < 0.2 and offsets[-20:].max() < 0.01, replan_hz  # never further off, then on the lane


@pytest.mark.parametrize("radius_m", [math.inf, 25.0])
@pytest.mark.parametrize("speed_mps", [1.0, 1.5, 2.0])
def test_a_slow_plan_from_beside_its_lane_joins_it_without_swinging_at_2_hz(radius_m, speed_mps):
    """The plan joins its path no sooner than the steering rate can follow (simeval.tracking.join_time_s): a plan
    whose spline reached the lane at its first point, 0.5 s (1 m at 2 m/s) ahead, asked for more than the steering
    rate gives, and replanned at 2 Hz the ego swung about the lane."""
    offsets = _lane_offsets(radius_m, 2.0, speed_mps=speed_mps, seconds=12.0)
    assert offsets.max() < 0.15 and offsets[-20:].max() < 0.1  # before: 0.6-1.9 m, still swinging after 12 s
