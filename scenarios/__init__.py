"""Where scenes come from: nuScenes (real or the embedded generated copy) and highway-env.

Imports only the core (`simeval`); never `predictors` or the shell.
"""
from __future__ import annotations

from scenarios.nuscenes import NuScenesSource

__all__ = ["NuScenesSource"]
