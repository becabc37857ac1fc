"""The trainable CoverNet model kinds and the prompt each reads (torch-free, so the CLI can list them quickly)."""
from __future__ import annotations

KINDS = ("image", "text", "text-discrete", "joint", "text-agents", "joint-agents")  # the models `simeval train` trains
PROMPT_OF_KIND = {"text": "bezier", "text-discrete": "discretized", "joint": "bezier",
                  "text-agents": "bezier-agents", "joint-agents": "bezier-agents"}  # predictors.encoders.PROMPT_TYPES
# the kinds whose prompt lists the nearest other agents, and the kind each is otherwise (network, training settings)
AGENTS_KINDS = {"text-agents": "text", "joint-agents": "joint"}
AGENTS_PROMPT_NEIGHBOURS = 5  # [agents] the nearest other agents a "bezier-agents" prompt lists
JOINT_TEXT_PART = {"joint": "text", "joint-agents": "text-agents"}  # a joint kind freezes an image model and this kind
PROFILE_NAMES = ("default", "paper")  # predictors.train.PROFILES, in this order
HEAD_NAMES = ("linear", "covernet")  # predictors.covernet.HEADS, in this order
PRECISION_NAMES = ("fp32", "bf16", "fp16")  # predictors.train.PRECISIONS, in this order (--precision)
FINETUNE_MODES = ("frozen", "full", "lora")  # --finetune: how a pre-trained encoder trains (predictors.encoders)
LORA_RANK = 8  # --lora-rank default: r of the adapters' low-rank update B A
LORA_ALPHA = 16.0  # --lora-alpha default: the update is scaled by alpha / r
# --lora-targets default per architecture (transformers model_type): the attention query / value projections, by
# their module names in the installed transformers (its BEiT names them q_proj / v_proj, older ones query / value)
LORA_TARGETS = {"bert": ("query", "value"), "distilbert": ("q_lin", "v_lin"), "beit": ("q_proj", "v_proj")}
# the names of transformers 4.x, taken when the model has those and not the ones above (its BEiT: query / value)
LORA_TARGETS_OF_TRANSFORMERS_4 = {"beit": ("query", "value")}
DECODER_NAMES = ("covernet", "mtp")  # predictors.decoders.DECODERS, in this order (--decoder)
# MTP's M (--mtp-modes): the devkit's MTP class takes num_modes without a default and its own runs use 1
# (nuscenes/prediction/tests/run_mtp.py --num_modes); 10 gives minADE_5 / minADE_10 something to choose from
MTP_MODES = 10

