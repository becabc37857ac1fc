"""Training of the CoverNet image / text / joint predictors, composed by concern:

- `profiles`: the named profiles (`default` for a 2-core CPU, `paper`), their optimisation settings, what they make
  of the options (the model config, `--finetune`, the decoder's outputs: `decoder_modes`);
- `features`: the scenes of a split and their frozen-stage features, collected over chunks (`collect`);
- `loop`: the epochs, the selection loss, the best checkpoint and the resume state (`fit`);
- `distributed`: devices, processes and precision under `accelerate launch`;
- `checkpoints`: the checkpoint folders (`default_folder`), the run a resume must match, the checkpoints a run
  starts from;
- `dry_run`: the model a profile would train, without weights or data (`architecture`);
- `run`: `train(kind, train_source, selection_source, **options)`, which puts them together (`TrainingSettings`).

What a kind reads and how its scenes become features is its input object's (predictors.inputs), asked by the model
and by these modules instead of a branch on the kind. Every kind trains with either decoder (predictors.decoders,
`--decoder`): `covernet` over a trajectory set or `mtp` with M regressed trajectories (`--mtp-modes`) and no set.
Scenes come through the `simeval.source.SceneSource` interface; this package never opens a dataset itself (the
shell's `simeval.app.zoo` does, and trains a missing default checkpoint on first use).
"""
from __future__ import annotations

from predictors.train.checkpoints import (data_fingerprint, default_folder, folder_overrides, is_finished,
                                          load_stage_start, weights_digest)
from predictors.train.distributed import PRECISIONS, is_main_process, launched_world_size, resolve_device, shard
from predictors.train.dry_run import architecture
from predictors.train.features import ChunkFeatures, MapChunks, Samples, collect, future_speed_range_mps, subset, _scenes
from predictors.train.loop import evaluate_loss, fit
from predictors.train.profiles import (PROFILES, DecoderModes, FinetuneStage, Profile, TrainConfig, check_finetune,
                                       decoder_modes, finetune_stage, get_profile, head_of, model_config)
from predictors.train.run import TrainingSettings, train, train_with

__all__ = ["PRECISIONS", "PROFILES", "ChunkFeatures", "DecoderModes", "FinetuneStage", "MapChunks", "Profile",
           "Samples", "TrainConfig", "TrainingSettings", "architecture", "check_finetune", "collect",
           "data_fingerprint", "decoder_modes", "default_folder", "evaluate_loss", "finetune_stage", "fit",
           "folder_overrides", "future_speed_range_mps", "get_profile", "head_of", "is_finished", "is_main_process",
           "launched_world_size", "load_stage_start", "model_config", "resolve_device", "shard", "subset", "train",
           "train_with", "weights_digest"]
