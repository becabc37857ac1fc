"""NuScenesReplay: closed-loop log replay of a nuScenes-format scene; the ego is a logged agent on a bicycle model.

The ego is the agent of a prediction token `instance_sample`; from that keyframe on it is driven by the
policy through a kinematic bicycle (the same model and action convention as highway-env's ContinuousAction:
[acceleration, steering] in [-1, 1] -> +-5 m/s^2, +-pi/4 rad, steering positive = clockwise, so one policy
drives both). Every other annotated agent replays its log, non-reactive, interpolated linearly between
keyframes. The simulation and the policy step 0.1 s (10 Hz, as highway-env's and nuPlan's); the episode lasts
the ego's remaining log (and ends at a collision). Collisions are oriented-box overlaps in shapely at every
step; off-road is the ego box against the map's drivable area. Observations are SceneObservation's
{raster, prompt, state}; the Scene at the simulated pose is built from the devkit map through
`scenarios.nuscenes.NuScenesSource`'s map index, exactly as the source builds its own scenes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from scenarios.nuscenes import NuScenesSource, quaternion_yaw_rad, scene_at
from simeval.closed_loop import is_offroad
from simeval.dynamics import action_to_controls, checked_action, bicycle_step, yaw_rate_radps
from simeval.geometry import box_polygon, world_to_agent, wrap_angle, yaw_world_to_agent
from simeval.gym.wrappers import scene_observation, scene_observation_space
from simeval.scene import FUTURE_STEPS, HISTORY_HZ, HISTORY_S, OtherAgent, Pose, Scene, TargetAgent

SIM_DT_S = 0.1  # [s] simulation step
POLICY_DT_S = 0.1  # [s] policy step: one action per simulation step (the logged agents are interpolated at any t)


@dataclass(frozen=True)
class Track:
    """One logged agent: keyframe states, world frame.

    t_s: (N,) [s] since the episode start; xy: (N, 2) [m]; yaw: (N,) [rad] unwrapped; size (length, width) [m].
    """

    instance: str
    category: str
    t_s: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    length_m: float
    width_m: float

    def at(self, t: float) -> tuple[np.ndarray, float] | None:
        """Interpolated (xy, yaw) at time t, None outside the logged interval."""
        if t < self.t_s[0] - 1e-6 or t > self.t_s[-1] + 1e-6:
            return None
        xy = np.array([np.interp(t, self.t_s, self.xy[:, 0]), np.interp(t, self.t_s, self.xy[:, 1])])
        return xy, float(np.interp(t, self.t_s, self.yaw))

    def speed_at(self, t: float) -> float:
        if len(self.t_s) < 2:
            return 0.0
        i = int(np.clip(np.searchsorted(self.t_s, t) - 1, 0, len(self.t_s) - 2))
        dt = self.t_s[i + 1] - self.t_s[i]
        return float(np.linalg.norm(self.xy[i + 1] - self.xy[i]) / dt) if dt > 0 else 0.0


MOVING_M = 10.0  # [m] an ego candidate must drive at least this far in its next 6 s


def replay_starts(source) -> list[str]:
    """One prediction token per nuScenes scene of the source's split, in scene order.

    Per scene: the earliest keyframe's agent that drives at least MOVING_M in its logged 6 s future (a
    parked car makes no closed-loop test) and whose velocity the devkit can estimate (it has a previous
    keyframe), ties broken by token; failing that the criteria are dropped in that order.
    """
    nusc, helper = source.nusc, source.helper
    best: dict[str, tuple] = {}
    for tok in source.tokens:
        instance, sample = tok.split("_")
        rec = nusc.get("sample", sample)
        future = np.asarray(helper.get_future_for_agent(instance, sample, 6.0, in_agent_frame=False)).reshape(-1, 2)
        ann = helper.get_sample_annotation(instance, sample)
        path = np.concatenate([np.asarray(ann["translation"][:2])[None], future]) if len(future) else np.zeros((1, 2))
        moving = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) >= MOVING_M
        has_velocity = bool(np.isfinite(helper.get_velocity_for_agent(instance, sample)))
        key = (not moving, not has_velocity, rec["timestamp"], tok)
        if rec["scene_token"] not in best or key < best[rec["scene_token"]]:
            best[rec["scene_token"]] = key
    return [key[-1] for key in sorted(best.values(), key=lambda k: (k[-2], k[-1]))]


class NuScenesReplay(gym.Env):
    """Closed-loop replay of a nuScenes-format log (see the module docstring).

    source: a scenarios.nuscenes.NuScenesSource (default: the embedded dataset's `split`).
    token:  the prediction token `instance_sample` whose agent is the ego; None picks one of
            `replay_starts(source)` with the reset seed (or `options={"token": ...}` at reset).

    Reward, for reinforcement-learning users (simeval's own scores ignore it and use
    `simeval.closed_loop`): progress along the ego's heading in the step / 10 m, -1 for a collision,
    -0.1 while off the drivable area. info: collision, offroad, time_s, token, distance_to_logged_ego_m.
    Actions are highway-env's ContinuousAction, float32 (2,) in [-1, 1]; anything else raises ValueError
    before the state changes. `advance(action)` is `step` without building the observation (raster and
    prompt), for harnesses that read `env.scene`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1 / POLICY_DT_S}

    def __init__(self, source=None, token: str | None = None, dataroot=None, version: str | None = None,
                 split: str = "val", render_mode: str | None = None) -> None:
        if source is None:
            source = NuScenesSource(dataroot=dataroot, version=version, split=split)
        self.source = source
        self.fixed_token = token
        self.render_mode = render_mode
        self.starts = replay_starts(source)
        if not self.starts:
            raise ValueError(f"NuScenesReplay: the {source.split} split of {source.dataroot} has no prediction token")
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.observation_space = scene_observation_space()
        self.policy_dt_s = POLICY_DT_S
        self.scene: Scene | None = None

    # ---------------------------------------------------------------- episode set-up
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        token = (options or {}).get("token") or self.fixed_token
        if token is None:
            token = self.starts[int(self.np_random.integers(len(self.starts)))]
        self.token = token
        self._load(token)
        self.scene = self._make_scene()
        return scene_observation(self.scene), self._info(False, False)

    def _load(self, token: str) -> None:
        nusc, helper = self.source.nusc, self.source.helper
        try:
            instance, sample = token.split("_")
            ann = helper.get_sample_annotation(instance, sample)
        except (ValueError, KeyError) as exc:
            raise ValueError(f"NuScenesReplay: unknown prediction token {token!r}; expected instance_sample") from exc
        self.instance, self.start_sample = instance, sample
        start_rec = nusc.get("sample", sample)
        t0 = start_rec["timestamp"]
        self.location = helper.get_map_name_from_sample_token(sample)
        self.index = self.source.map_index(self.location)
        # every keyframe of the scene, with their annotations, from 2 s before the start
        tracks: dict[str, list] = {}
        rec = nusc.get("sample", nusc.get("scene", start_rec["scene_token"])["first_sample_token"])
        while True:
            t = 1e-6 * (rec["timestamp"] - t0)
            if t >= -HISTORY_S - 0.2:
                for a in helper.get_annotations_for_sample(rec["token"]):
                    tracks.setdefault(a["instance_token"], []).append((t, a))
            if not rec["next"]:
                break
            rec = nusc.get("sample", rec["next"])
        # agents in the start sample's annotation order (the order the devkit raster draws them), then the rest
        start_order = [a["instance_token"] for a in helper.get_annotations_for_sample(sample)]
        order = start_order + [inst for inst in tracks if inst not in set(start_order)]
        self.target_index = start_order.index(instance)
        self.tracks: dict[str, Track] = {}
        for inst in order:
            items = tracks[inst]
            t = np.array([i[0] for i in items])
            xy = np.array([i[1]["translation"][:2] for i in items], dtype=np.float64)
            yaw = np.unwrap(np.array([quaternion_yaw_rad(i[1]["rotation"]) for i in items]))
            first = items[0][1]
            self.tracks[inst] = Track(inst, first["category_name"], t, xy, yaw, float(first["size"][1]), float(first["size"][0]))
        ego = self.tracks.pop(instance)
        self.ego_track = ego
        future = ego.t_s >= -1e-6
        self.logged_path_world = ego.xy[future]
        self.max_steps = int(math.floor(ego.t_s[-1] / POLICY_DT_S + 1e-6))
        if self.max_steps < 1:
            raise ValueError(f"NuScenesReplay: token {token!r} has no logged future to replay")
        # the ego's state at the start, from the devkit's helper (NaN -> 0, as the source does)
        speed = helper.get_velocity_for_agent(instance, sample)
        self.state = [float(ann["translation"][0]), float(ann["translation"][1]), quaternion_yaw_rad(ann["rotation"]),
                      float(speed) if np.isfinite(speed) else 0.0]
        self.ego_category = ann["category_name"]
        self.ego_length, self.ego_width = float(ann["size"][1]), float(ann["size"][0])
        self.t = 0.0
        self.steps = 0
        self.last_accel = 0.0
        self.last_yaw_rate = 0.0
        past = ego.t_s < -1e-6  # the logged past seeds the ego's history
        self.history = [(float(t), float(p[0]), float(p[1]), float(w)) for t, p, w in zip(ego.t_s[past], ego.xy[past], ego.yaw[past])]
        self.history.append((0.0, self.state[0], self.state[1], self.state[2]))

    # ---------------------------------------------------------------- dynamics
    def step(self, action):
        reward, terminated, truncated, info = self.advance(action)
        return scene_observation(self.scene), reward, terminated, truncated, info

    def advance(self, action) -> tuple[float, bool, bool, dict]:
        """One step of the episode without the observation: (reward, terminated, truncated, info); the Scene at
        the new state is `self.scene`."""
        accel, steering_left = action_to_controls(checked_action(action, self.action_space))
        collision = False
        x0, y0 = self.state[0], self.state[1]
        for _ in range(int(round(POLICY_DT_S / SIM_DT_S))):
            x, y, yaw, v = self.state
            self.last_yaw_rate = yaw_rate_radps(v, steering_left, self.ego_length)
            self.state = list(bicycle_step(x, y, yaw, v, accel, steering_left, self.ego_length, SIM_DT_S))
            self.t = round(self.t + SIM_DT_S, 9)
            if self._collides():
                collision = True
                break
        self.last_accel = accel
        self.steps += 1
        self.history.append((self.t, self.state[0], self.state[1], self.state[2]))
        self.scene = self._make_scene()
        offroad = is_offroad(self.scene)
        heading = np.array([math.cos(self.state[2]), math.sin(self.state[2])])
        progress = float(np.dot([self.state[0] - x0, self.state[1] - y0], heading))
        reward = progress / 10.0 - (1.0 if collision else 0.0) - (0.1 if offroad else 0.0)
        terminated = collision
        truncated = not terminated and self.steps >= self.max_steps
        return reward, terminated, truncated, self._info(collision, offroad)

    def _ego_box(self):
        x, y, yaw, _ = self.state
        return box_polygon((x, y), yaw, self.ego_length, self.ego_width)

    def _collides(self) -> bool:
        ego = self._ego_box()
        for tr in self.tracks.values():
            at = tr.at(self.t)
            if at is not None and ego.intersects(box_polygon(at[0], at[1], tr.length_m, tr.width_m)):
                return True
        return False

    def _info(self, collision: bool, offroad: bool) -> dict:
        logged = self.ego_track.at(min(self.t, float(self.ego_track.t_s[-1])))
        dist = float(np.linalg.norm(np.array(self.state[:2]) - logged[0])) if logged else float("nan")
        return {"collision": collision, "offroad": offroad, "time_s": self.t, "token": self.token,
                "distance_to_logged_ego_m": dist}

    # ---------------------------------------------------------------- scene at the simulated pose
    def _past(self, samples: list[tuple[float, float, float, float]], pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        arr = np.array(samples)
        times = self.t - np.arange(int(HISTORY_S * HISTORY_HZ), 0, -1) / HISTORY_HZ
        times = times[times >= arr[0, 0] - 1e-6]
        if len(times) == 0:
            return np.zeros((0, 2)), np.zeros(0)
        xy = np.stack([np.interp(times, arr[:, 0], arr[:, 1]), np.interp(times, arr[:, 0], arr[:, 2])], axis=1)
        yaw = np.interp(times, arr[:, 0], np.unwrap(arr[:, 3]))
        return world_to_agent(xy, pose), np.atleast_1d(yaw_world_to_agent(yaw, pose))

    def _make_scene(self) -> Scene:
        x, y, yaw, v = self.state
        pose = Pose(x, y, float(wrap_angle(yaw)))
        past_xy, past_yaw = self._past(self.history, pose)
        target = TargetAgent(self.ego_category, v, self.last_accel, self.last_yaw_rate, self.ego_length,
                             self.ego_width, past_xy=past_xy, past_yaw_rad=past_yaw)
        agents = []
        target_index = 0  # the target's place among the agents present now (the devkit's drawing order)
        for k, tr in enumerate(self.tracks.values()):
            at = tr.at(self.t)
            if at is None:
                continue
            target_index += k < self.target_index
            keys = [(float(t), float(p[0]), float(p[1]), float(w)) for t, p, w in zip(tr.t_s, tr.xy, tr.yaw) if t < self.t - 1e-6]
            keys.append((self.t, float(at[0][0]), float(at[0][1]), at[1]))
            p_xy, p_yaw = self._past(keys, pose)
            agents.append(OtherAgent(tr.category, world_to_agent(at[0], pose), float(yaw_world_to_agent(at[1], pose)),
                                     tr.length_m, tr.width_m, past_xy=p_xy, past_yaw_rad=p_yaw,
                                     speed_mps=tr.speed_at(self.t), token=tr.instance))
        return scene_at(self.index, pose, target, agents, future_xy=self._logged_future(pose),
                        instance_token=self.instance, sample_token=self.start_sample, target_index=target_index)

    def _logged_future(self, pose: Pose) -> np.ndarray:
        """(12, 2) the logged ego's next 6 s in the simulated ego's frame (what an oracle would follow).

        Past the end of the log it continues at the log's last velocity, so the last steps have a future too.
        """
        tr = self.ego_track
        times = self.t + np.arange(1, FUTURE_STEPS + 1) / HISTORY_HZ
        xy = np.stack([np.interp(times, tr.t_s, tr.xy[:, 0]), np.interp(times, tr.t_s, tr.xy[:, 1])], axis=1)
        beyond = times > tr.t_s[-1]
        if beyond.any() and len(tr.t_s) >= 2:
            velocity = (tr.xy[-1] - tr.xy[-2]) / max(tr.t_s[-1] - tr.t_s[-2], 1e-6)
            xy[beyond] = tr.xy[-1] + np.outer(times[beyond] - tr.t_s[-1], velocity)
        return world_to_agent(xy, pose)

    def render(self):
        if self.render_mode == "rgb_array" and self.scene is not None:
            from simeval.representations import rasterize

            return rasterize(self.scene)
        return None
