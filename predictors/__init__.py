"""Trajectory predictors: physics baselines, trajectory sets, encoders, the CoverNet head, training, checkpoints.

This package imports only the core (`simeval`); it never builds a scene source itself. The built-in
predictors are registered as entry points of `simeval.predictors` (pyproject.toml) and made by name through
`simeval.predictor.make` (trained ones through the shell's model zoo, `simeval.app.zoo`).
"""
from __future__ import annotations

from simeval.predictor import Prediction, Predictor

__all__ = ["Prediction", "Predictor"]
