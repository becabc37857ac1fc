"""Trajectory predictors: physics baselines, CoverNet-style image / text / joint models, training."""
