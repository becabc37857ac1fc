"""The rows of the paper's Table I and of `simeval nuscenes --model all --profile ...`, with the paper's figures.

A row is a predictor and, for a trained one, how it is trained (encoder, head, trajectory-set size under a
profile). The paper profile defines the paper's rows: the two physics baselines and its 21 trained rows (seven
models at 64 / 415 / 2206 modes, the eps = 8 / 4 / 2 m sets). Each row carries the paper's figures, printed beside
ours by `--compare-paper`, and its bracketed parameter count, which `simeval train --dry-run` must match
(tests/predictors/test_heads.py).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from predictors.kinds import KINDS as TRAINABLE

# the paper's metric columns, in its order (Table I; the names of simeval.report.TABLE_I_COLUMNS)
PAPER_COLUMNS = ("minADE_1", "minADE_5", "minADE_10", "MissRate_1", "MissRate_5", "MissRate_10", "minFDE_1")
PAPER_MODES = (64, 415, 2206)  # the set sizes of its rows (its caption's eps = 8, 4, 2 m)
RESNET_50, RESNET_152 = "microsoft/resnet-50", "microsoft/resnet-152"


@dataclass(frozen=True)
class Row:
    """One row of a Table I run.

    label:       the Method column ("BEiT-B", "cv").
    model:       the predictor: a registered name, an import path or a checkpoint folder.
    modes:       the trajectory-set size a trained row uses (None: the command's --modes / --trajectory-set).
    image_model, text_model, head: how a trained row is trained beyond its profile's defaults (None: the profile's).
    paper:       the paper's figures in PAPER_COLUMNS order (None where it has none, N/A cells None).
    paper_params_m: [M] the paper's bracketed parameter count.
    """

    label: str
    model: str
    modes: int | None = None
    image_model: str | None = None
    text_model: str | None = None
    head: str | None = None
    paper: tuple[float | None, ...] | None = None
    paper_params_m: int | None = None

    @property
    def trained(self) -> bool:
        return self.model in TRAINABLE

    @property
    def slug(self) -> str:
        """The row's folder name under --checkpoint-dir: "beit-b-415", "text"."""
        name = self.label if self.modes is None else f"{self.label}-{self.modes}"
        return re.sub(r"[^a-z0-9.]+", "-", name.lower()).strip("-")

    def train_options(self) -> list[str]:
        """The `simeval train` options that train this row (profile and dataset aside)."""
        opts = ["--model", self.model]
        opts += ["--image-encoder", self.image_model] if self.image_model else []
        opts += ["--text-encoder", self.text_model] if self.text_model else []
        opts += ["--head", self.head] if self.head else []
        opts += ["--modes", str(self.modes)] if self.modes else []
        return opts


BASELINES = (  # Table I's physics rows (taken over from the CoverNet paper)
    Row("cv", "cv", paper=(4.61, 4.61, 4.61, 0.91, 0.91, 0.91, 11.21), paper_params_m=0),
    Row("oracle", "oracle", paper=(3.70, 3.70, 3.70, 0.88, 0.88, 0.88, 9.09), paper_params_m=0),
)

# (label, model, image encoder, head, {modes: (paper params [M], figures)}) of the trained rows, in Table I's order
_NA = None
_PAPER_TRAINED = (
    ("CoverNet", "image", RESNET_50, "covernet", {64: (32, (5.16, 2.41, 2.18, _NA, 0.92, _NA, 10.84)),
                                                  415: (34, (5.07, 2.31, 1.76, _NA, 0.83, _NA, 10.62)),
                                                  2206: (41, (5.41, 2.62, 1.92, _NA, 0.76, _NA, 11.36))}),
    ("ResNet-50", "image", RESNET_50, None, {64: (24, (5.07, 2.56, 2.20, 0.95, 0.92, 0.92, 10.61)),
                                             415: (24, (4.80, 2.45, 1.86, 0.94, 0.82, 0.76, 10.18)),
                                             2206: (28, (5.31, 2.80, 2.11, 0.93, 0.76, 0.64, 11.22))}),
    ("ResNet-152", "image", RESNET_152, None, {64: (58, (4.86, 2.47, 2.17, 0.95, 0.92, 0.92, 10.15)),
                                               415: (59, (4.51, 2.33, 1.80, 0.93, 0.81, 0.76, 9.57)),
                                               2206: (63, (4.72, 2.58, 1.94, 0.93, 0.75, 0.63, 10.05))}),
    ("BEiT-B", "image", None, None, {64: (86, (4.31, 2.32, 2.12, 0.95, 0.92, 0.92, 9.12)),
                                     415: (86, (3.92, 1.98, 1.57, 0.92, 0.79, 0.74, 8.46)),
                                     2206: (88, (4.20, 2.29, 1.75, 0.91, 0.72, 0.59, 9.22))}),
    ("DistilBERT-discr", "text-discrete", None, None, {64: (67, (4.58, 2.42, 2.18, 0.95, 0.92, 0.92, 10.25)),
                                                       415: (67, (4.31, 2.24, 1.74, 0.92, 0.80, 0.75, 9.97)),
                                                       2206: (69, (4.86, 2.80, 2.11, 0.91, 0.70, 0.57, 11.30))}),
    ("DistilBERT", "text", None, None, {64: (67, (4.45, 2.39, 2.16, 0.95, 0.92, 0.92, 9.94)),
                                        415: (67, (4.23, 2.20, 1.70, 0.93, 0.80, 0.75, 9.81)),
                                        2206: (69, (4.56, 2.55, 1.94, 0.91, 0.70, 0.56, 10.57))}),
    ("BEiT-B-DistilBERT", "joint", None, None, {64: (159, (3.93, 2.23, 2.10, 0.94, 0.92, 0.92, 8.50)),
                                                415: (160, (3.62, 1.87, 1.49, 0.92, 0.78, 0.73, 8.09)),
                                                2206: (168, (3.73, 2.00, 1.53, 0.90, 0.66, 0.52, 8.41))}),
)
PAPER_ROWS = BASELINES + tuple(
    Row(label, model, modes, image_model=image_model, head=head, paper=figures, paper_params_m=params)
    for label, model, image_model, head, per_modes in _PAPER_TRAINED for modes, (params, figures) in per_modes.items())


def profile_rows(profile: str, names: list[str]) -> list[Row]:
    """The rows `--model all` evaluates under `profile`: the paper's Table I for "paper"; for "default" one row per
    registered predictor `names` (the trained ones at the command's set), the physics baselines with the paper's
    figures."""
    if profile == "paper":
        return list(PAPER_ROWS)
    baselines = {row.model: row for row in BASELINES}
    return [baselines.get(name, Row(name, name)) for name in names]


def single_rows(model: str, with_baselines: bool = True) -> list[Row]:
    """The rows of `--model M`: the physics baselines above M's unless `with_baselines` is False."""
    rows = [row for row in BASELINES if with_baselines or row.model == model]
    return rows + ([] if any(row.model == model for row in BASELINES) else [Row(model, model)])
