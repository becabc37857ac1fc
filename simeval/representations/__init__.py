"""The paper's two scene representations: the CoverNet raster and the text prompts (Bézier and discretized).

    from simeval.representations import rasterize, bezier_prompt, discretized_prompt
"""
from __future__ import annotations

from simeval.representations.prompts import (
    PromptStats,
    bezier_prompt,
    bezier_prompt_from_controls,
    discretized_prompt,
    nearest_agents,
    prompt_from_lane_points,
    prompt_lanes,
    prompt_stats,
)
from simeval.representations.raster import DEFAULT_CONFIG, RasterConfig, agent_color, lane_colors, rasterize

__all__ = [
    "DEFAULT_CONFIG", "PromptStats", "RasterConfig", "agent_color", "bezier_prompt", "bezier_prompt_from_controls",
    "discretized_prompt", "lane_colors", "nearest_agents", "prompt_from_lane_points", "prompt_lanes", "prompt_stats", "rasterize",
]
