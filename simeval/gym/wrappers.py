"""SceneObservation: turns any highway-env environment's observation into a raster, a prompt and a state vector."""
from __future__ import annotations

import string
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import read_from_shared_memory

from scenarios.highway import SceneTracker, make_env
from simeval.gym.actions import checked_action
from simeval.representations import DEFAULT_CONFIG, bezier_prompt, rasterize
from simeval.scene import Scene

RASTER_SHAPE = DEFAULT_CONFIG.shape  # (H, W, RGB) uint8: the paper's 0.1 m/px raster, (500, 500, 3)
PROMPT_MAX_CHARS = 32768  # far above the longest Bézier prompt of a highway-env scene
PROMPT_CHARSET = string.printable + "²°"  # the template prints [m/s²]
STATE_BOUND = 1000.0  # |speed| [m/s], |acceleration| [m/s^2], |yaw rate| [rad/s] far above anything a vehicle does
STATE_SIZE = 3  # speed [m/s], acceleration [m/s^2], yaw rate [rad/s]
OBS_KEYS = ("raster", "prompt", "state")  # an observation's keys, all of them by default
RASTER_PX = RASTER_SHAPE[0]  # [px] the default raster side: the paper's raster as it is


class PromptText(spaces.Text):
    """The prompt's Text space; batched by gymnasium's vector envs as a tuple of N strings, in both modes.

    AsyncVectorEnv (gymnasium 1.4, shared_memory=True) reads its shared observation buffer once, at construction,
    and relies on what it read being live numpy views; a plain Text batch read then is a tuple of str frozen at the
    empty buffer, so every step would return blank prompts. For this space the read gives `SharedPrompts`, which
    decodes the buffer whenever it is accessed.
    """


class SharedPrompts(Sequence):
    """The N prompts in an AsyncVectorEnv's shared buffer, decoded (by gymnasium's own Text decoding) on access.

    The vector env returns a deep copy of its observations by default (copy=True): that copy is a plain tuple of
    str. With copy=False this live sequence is returned itself.
    """

    def __init__(self, space: PromptText, buffer, n: int) -> None:
        self.space, self.buffer, self.n = space, buffer, n

    def _decode(self) -> tuple[str, ...]:
        return read_from_shared_memory.dispatch(spaces.Text)(self.space, self.buffer, n=self.n)

    def __getitem__(self, index):
        return self._decode()[index]

    def __len__(self) -> int:
        return self.n

    def __deepcopy__(self, memo) -> tuple[str, ...]:
        return self._decode()

    def __eq__(self, other) -> bool:
        return tuple(self) == (tuple(other) if isinstance(other, Sequence) else other)

    def __repr__(self) -> str:
        return f"SharedPrompts({self._decode()!r})"


@read_from_shared_memory.register(PromptText)
def _read_prompts(space: PromptText, shared_memory, n: int = 1) -> SharedPrompts:
    return SharedPrompts(space, shared_memory, n)


@dataclass(frozen=True)
class ObservationOptions:
    """What an observation holds: the env options `obs_keys` and `raster_px`, checked.

    keys:      the observation's keys, a non-empty subset of OBS_KEYS (stable-baselines3 takes ("raster", "state"):
               it has no policy for the Text prompt); keys left out are not computed.
    raster_px: [px] side of the square raster, 1 to 500. The window is always the paper's (0.1 m/px, 40 m ahead,
               10 m behind, 25 m each side); below 500 the 500 px raster is area-averaged (cv2 INTER_AREA) to
               raster_px, so it shows the same road at a coarser pixel (64: 0.78 m/px), e.g. for a small CNN.
    """

    keys: tuple[str, ...] = OBS_KEYS
    raster_px: int = RASTER_PX

    def __post_init__(self) -> None:
        keys = self.keys
        if isinstance(keys, (str, bytes)) or not isinstance(keys, Sequence) or not keys \
                or any(k not in OBS_KEYS for k in keys) or len(set(keys)) != len(keys):
            raise ValueError(f"obs_keys must be a non-empty tuple of distinct keys out of {OBS_KEYS}, not {keys!r}")
        px = self.raster_px
        if isinstance(px, (bool, np.bool_)) or not isinstance(px, (int, np.integer)) or not 1 <= px <= RASTER_PX:
            raise ValueError(f"raster_px must be an integer from 1 to {RASTER_PX} (the side of the square raster in "
                             f"pixels; {RASTER_PX}: the paper's 0.1 m/px), not {px!r}")
        object.__setattr__(self, "keys", tuple(keys))
        object.__setattr__(self, "raster_px", int(px))

    def space(self) -> spaces.Dict:
        """The observation space: Dict of the keys (see `scene_observation_space`)."""
        every = {
            "raster": lambda: spaces.Box(0, 255, (self.raster_px, self.raster_px, RASTER_SHAPE[2]), dtype=np.uint8),
            "prompt": lambda: PromptText(max_length=PROMPT_MAX_CHARS, min_length=0, charset=PROMPT_CHARSET),
            "state": lambda: spaces.Box(-STATE_BOUND, STATE_BOUND, (STATE_SIZE,), dtype=np.float32),
        }
        return spaces.Dict({key: every[key]() for key in self.keys})

    def observe(self, scene: Scene) -> dict:
        """The observation of a Scene (see `scene_observation`)."""
        obs = {}
        if "raster" in self.keys:
            raster = rasterize(scene)
            if self.raster_px != RASTER_PX:
                raster = cv2.resize(raster, (self.raster_px, self.raster_px), interpolation=cv2.INTER_AREA)
            obs["raster"] = np.ascontiguousarray(raster, dtype=np.uint8)
        if "prompt" in self.keys:
            prompt = bezier_prompt(scene)
            if len(prompt) > PROMPT_MAX_CHARS:
                raise ValueError(f"scene_observation: the prompt has {len(prompt)} characters, more than the "
                                 f"observation space's {PROMPT_MAX_CHARS}; raise PROMPT_MAX_CHARS")
            obs["prompt"] = prompt
        if "state" in self.keys:
            obs["state"] = scene.target.state_vector.astype(np.float32)
        return obs


def scene_observation_space(options: ObservationOptions | None = None) -> spaces.Dict:
    """Dict(raster: Box uint8 (500, 500, 3), prompt: Text (PromptText), state: Box float32 (3,)) by default;
    `options` chooses the keys and the raster's side."""
    return (options or ObservationOptions()).space()


def scene_observation(scene: Scene, options: ObservationOptions | None = None) -> dict:
    """The observation of a Scene: {"raster": (500, 500, 3) uint8, "prompt": str, "state": (3,) float32} by
    default; `options` chooses the keys and the raster's side."""
    return (options or ObservationOptions()).observe(scene)


class SceneObservation(gym.ObservationWrapper):
    """Wraps a highway-env environment so each observation is the ego's Scene as raster + prompt + state.

    The Scene itself stays available as `wrapper.scene` (policies predict from it). obs_keys, raster_px: which
    keys and what raster side (`ObservationOptions`; ValueError on anything else).
    """

    def __init__(self, env: gym.Env, obs_keys: Sequence[str] = OBS_KEYS, raster_px: int = RASTER_PX) -> None:
        super().__init__(env)
        self.options = ObservationOptions(obs_keys, raster_px)
        self.tracker = SceneTracker(env)
        self.observation_space = self.options.space()
        self.scene: Scene | None = None

    def observation(self, observation) -> dict:
        self.tracker.observe()
        self.scene = self.tracker.scene()
        return self.options.observe(self.scene)


class CheckedAction(gym.ActionWrapper):
    """Refuses any action that is not a member of the action space with a ValueError, before the env steps
    (`simeval.gym.actions.checked_action`, the rule the replay env follows too).

    highway-env itself would clip a NaN into the state (which then never recovers), broadcast a wrong shape or
    truncate 2.7 to a menu choice.
    """

    def action(self, action):
        return checked_action(action, self.action_space)


def make_highway(env: str = "highway-fast-v0", render_mode: str | None = None, config: dict | None = None,
                 action: str = "continuous", obs_keys: Sequence[str] = OBS_KEYS,
                 raster_px: int = RASTER_PX) -> SceneObservation:
    """Entry point of `simeval/Highway-v0`: a highway-env environment with checked actions and SceneObservation
    (obs_keys, raster_px: see `ObservationOptions`)."""
    options = ObservationOptions(obs_keys, raster_px)  # checked before highway-env builds anything
    base = make_env(env, action=action, render_mode=render_mode, config=config)
    return SceneObservation(CheckedAction(base), options.keys, options.raster_px)
