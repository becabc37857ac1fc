"""simeval's gymnasium environments; importing this module registers simeval/Highway-v0 and simeval/NuScenesReplay-v0."""
from __future__ import annotations

import gymnasium as gym

from simeval.gym.actions import checked_action
from simeval.gym.wrappers import (OBS_KEYS, ObservationOptions, SceneObservation, make_highway, scene_observation,
                                  scene_observation_space)

__all__ = ["OBS_KEYS", "ObservationOptions", "SceneObservation", "checked_action", "make_highway",
           "scene_observation", "scene_observation_space"]

_ENVS = {
    "simeval/Highway-v0": "simeval.gym.wrappers:make_highway",
    "simeval/NuScenesReplay-v0": "simeval.gym.replay:NuScenesReplay",
}
for _id, _entry in _ENVS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_entry, disable_env_checker=False)
