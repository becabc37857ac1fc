"""simeval: evaluate trajectory predictors open loop (nuScenes metrics) and closed loop (as driving policies)."""
from __future__ import annotations

from simeval.scene import Lane, MapLayers, OtherAgent, Pose, Scene, TargetAgent

__all__ = ["Lane", "MapLayers", "OtherAgent", "Pose", "Scene", "TargetAgent"]
__version__ = "0.1.0"
