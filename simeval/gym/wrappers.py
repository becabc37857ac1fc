"""SceneObservation: turns any highway-env environment's observation into a raster, a prompt and a state vector."""
from __future__ import annotations

import string
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import read_from_shared_memory

from scenarios.highway import SceneTracker, make_env
from simeval.dynamics import checked_action
from simeval.representations import DEFAULT_CONFIG, bezier_prompt, rasterize
from simeval.scene import Scene

RASTER_SHAPE = DEFAULT_CONFIG.shape  # (H, W, RGB) uint8: the paper's 0.1 m/px raster, (500, 500, 3)
PROMPT_MAX_CHARS = 32768  # far above the longest Bézier prompt of a highway-env scene
PROMPT_CHARSET = string.printable + "²°"  # the template prints [m/s²]
STATE_BOUND = 1000.0  # |speed| [m/s], |acceleration| [m/s^2], |yaw rate| [rad/s] far above anything a vehicle does
STATE_SIZE = 3  # speed [m/s], acceleration [m/s^2], yaw rate [rad/s]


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


def scene_observation_space() -> spaces.Dict:
    """Dict(raster: Box uint8 (500, 500, 3), prompt: Text (PromptText), state: Box float32 (3,))."""
    return spaces.Dict({
        "raster": spaces.Box(0, 255, RASTER_SHAPE, dtype=np.uint8),
        "prompt": PromptText(max_length=PROMPT_MAX_CHARS, min_length=0, charset=PROMPT_CHARSET),
        "state": spaces.Box(-STATE_BOUND, STATE_BOUND, (STATE_SIZE,), dtype=np.float32),
    })


def scene_observation(scene: Scene) -> dict:
    """The observation of a Scene: {"raster": (500, 500, 3) uint8, "prompt": str, "state": (3,) float32}."""
    prompt = bezier_prompt(scene)
    if len(prompt) > PROMPT_MAX_CHARS:
        raise ValueError(f"scene_observation: the prompt has {len(prompt)} characters, more than the "
                         f"observation space's {PROMPT_MAX_CHARS}; raise PROMPT_MAX_CHARS")
    return {"raster": np.ascontiguousarray(rasterize(scene), dtype=np.uint8), "prompt": prompt,
            "state": scene.target.state_vector.astype(np.float32)}


class SceneObservation(gym.ObservationWrapper):
    """Wraps a highway-env environment so each observation is the ego's Scene as raster + prompt + state.

    The Scene itself stays available as `wrapper.scene` (policies predict from it).
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.tracker = SceneTracker(env)
        self.observation_space = scene_observation_space()
        self.scene: Scene | None = None

    def observation(self, observation) -> dict:
        self.tracker.observe()
        self.scene = self.tracker.scene()
        return scene_observation(self.scene)


class CheckedAction(gym.ActionWrapper):
    """Refuses actions outside the action space's shape, None and NaN / inf with a ValueError, before the env steps.

    highway-env itself would clip a NaN into the state (which then never recovers) or broadcast a wrong shape.
    """

    def action(self, action):
        space = self.action_space
        if isinstance(space, spaces.Box):
            return checked_action(action, space).astype(space.dtype)
        if action is None or not space.contains(np.int64(action) if np.ndim(action) == 0 else action):
            raise ValueError(f"action {action!r} is not in {space}")
        return action


def make_highway(env: str = "highway-fast-v0", render_mode: str | None = None, config: dict | None = None,
                 action: str = "continuous") -> SceneObservation:
    """Entry point of `simeval/Highway-v0`: a highway-env environment with checked actions and SceneObservation."""
    return SceneObservation(CheckedAction(make_env(env, action=action, render_mode=render_mode, config=config)))
