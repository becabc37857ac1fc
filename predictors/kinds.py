"""The trainable CoverNet model kinds and the prompt each reads (torch-free, so the CLI can list them quickly)."""
from __future__ import annotations

KINDS = ("image", "text", "text-discrete", "joint")  # the models `simeval train` trains
PROMPT_OF_KIND = {"text": "bezier", "text-discrete": "discretized"}  # joint reads Bézier prompts too
PROFILE_NAMES = ("default", "paper")  # predictors.train.PROFILES, in this order
HEAD_NAMES = ("linear", "covernet")  # predictors.covernet.HEADS, in this order
PRECISION_NAMES = ("fp32", "bf16", "fp16")  # predictors.train.PRECISIONS, in this order (--precision)
DECODER_NAMES = ("covernet", "mtp")  # predictors.decoders.DECODERS, in this order (--decoder)
# MTP's M (--mtp-modes): the devkit's MTP class takes num_modes without a default and its own runs use 1
# (nuscenes/prediction/tests/run_mtp.py --num_modes); 10 gives minADE_5 / minADE_10 something to choose from
MTP_MODES = 10
