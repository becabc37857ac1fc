"""`simeval show`: one sample as a picture -- raster, ground-truth future, top-5 predictions, and the prompt beside it."""
from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import numpy as np

from scenarios.nuscenes import default_split
from simeval.app.commands.nuscenes import say
from simeval.app.outputs import writable_folder
from simeval.app.request import ModelRequest
from simeval.app.zoo import load_predictor, open_source
from simeval.errors import UserError
from simeval.predictor import valid_predictions
from simeval.storage import replacing
from predictors.models import prompt_function
from simeval.representations import DEFAULT_CONFIG, bezier_prompt, rasterize

FIGURE_SIZE_IN = (16.0, 8.0)  # [inch] raster panel left, prompt panel right
FIGURE_DPI = 100  # -> a 1600 x 800 px PNG
TOP_MODES = 5
# modes 1..5 and the ground truth; chosen to stand out from the devkit raster's red / blue / cyan / white
_MODE_COLOURS = ["#ffd60a", "#ff2dff", "#32ff32", "#ff9f0a", "#bf5af2"]
_TRUTH_COLOUR = "#000000"


def raster_extent(config=None) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) [m] agent frame that `simeval.representations.rasterize` covers (left = -x)."""
    c = config or DEFAULT_CONFIG
    return (-c.meters_left, c.meters_right, -c.meters_behind, c.meters_ahead)


def render_sample(raster: np.ndarray, scene, prediction, prompt: str, path: str | Path, title: str = "",
                  top: int = TOP_MODES) -> Path:
    """Write a PNG (FIGURE_SIZE_IN at FIGURE_DPI): raster with ground truth and the `top` most probable modes, prompt text.

    raster: (H, W, 3) uint8, agent heading up; scene: its Scene (agent frame); prediction: simeval.predictor.Prediction.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.patheffects as pe
    import matplotlib.pyplot as plt

    with plt.style.context("default"):  # independent of the user's matplotlibrc
        return _render(plt, pe, raster, scene, prediction.ranked(), prompt, Path(path), title, top)


def _render(plt, pe, raster, scene, ranked, prompt: str, path: Path, title: str, top: int) -> Path:
    outline = [pe.Stroke(linewidth=3.6, foreground="white"), pe.Normal()]
    fig, (ax_img, ax_txt) = plt.subplots(1, 2, figsize=FIGURE_SIZE_IN, dpi=FIGURE_DPI,
                                         gridspec_kw={"width_ratios": [1, 1.15]})
    try:
        x0, x1, y0, y1 = raster_extent()
        ax_img.imshow(raster, extent=(x0, x1, y0, y1), origin="upper", interpolation="nearest")
        if scene.future_xy is not None:
            gt = np.vstack([[0.0, 0.0], scene.future_xy])  # (13, 2) from the current position
            ax_img.plot(gt[:, 0], gt[:, 1], "--s", ms=3, lw=2.0, color=_TRUTH_COLOUR, path_effects=outline,
                        label="ground truth", zorder=3)
        for i in range(min(top, len(ranked.probabilities))):
            traj = np.vstack([[0.0, 0.0], ranked.trajectories[i]])  # (13, 2)
            ax_img.plot(traj[:, 0], traj[:, 1], "-o", ms=3, lw=1.8, color=_MODE_COLOURS[i % len(_MODE_COLOURS)],
                        path_effects=[pe.Stroke(linewidth=3.4, foreground="black"), pe.Normal()],
                        label=f"mode {i + 1}: p = {ranked.probabilities[i]:.3f}", zorder=4 + top - i)
        ax_img.set_xlim(x0, x1)
        ax_img.set_ylim(y0, y1)
        ax_img.grid(False)
        ax_img.set_xlabel("x [m] (agent frame, left = -x)")
        ax_img.set_ylabel("y [m] (heading)")
        legend = ax_img.legend(loc="lower right", fontsize=8, facecolor="white", edgecolor="black", framealpha=0.9)
        for text in legend.get_texts():
            text.set_color("black")
        ax_img.set_title(title, fontsize=9)
        ax_txt.axis("off")
        lines = []
        for line in prompt.splitlines():
            lines.extend(textwrap.wrap(line, 105) or [""])
        size = 7.0 if len(lines) <= 80 else max(3.0, 7.0 * 80 / len(lines))
        ax_txt.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", family="monospace", fontsize=size,
                    transform=ax_txt.transAxes)
        fig.subplots_adjust(left=0.05, right=0.99, top=0.95, bottom=0.07, wspace=0.05)
        path.parent.mkdir(parents=True, exist_ok=True)
        with replacing(path) as tmp:
            fig.savefig(tmp, dpi=FIGURE_DPI, format="png")
    finally:
        plt.close(fig)
    return path


def pick_token(tokens: list[str], index: int | None, token: str | None) -> str:
    """The token chosen by --token or --index, with a clear error when it is not in the split."""
    if token is not None:
        if token not in tokens:
            raise UserError(f"--token {token}: not in this split ({len(tokens)} tokens; format INSTANCE_SAMPLE, "
                            f"e.g. {tokens[0]})")
        return token
    index = 0 if index is None else index
    if not 0 <= index < len(tokens):
        raise UserError(f"--index {index}: the split has {len(tokens)} tokens; use 0 .. {len(tokens) - 1}")
    return tokens[index]


def run(args) -> int:
    if not str(args.out).lower().endswith(".png"):
        raise UserError(f"--out {args.out}: the picture is written as PNG; give a FILE.png")
    if Path(args.out).is_dir():
        raise UserError(f"--out {args.out}: is a folder; give a FILE.png")
    writable_folder(Path(args.out).absolute().parent, "--out's folder")
    split = default_split(args.split, args.dataroot, args.version)
    source = open_source(args.dataroot, args.version, split)
    token = pick_token(list(source.tokens), args.index, args.token)
    scene = source.scene(token)
    predictor = load_predictor(ModelRequest.from_args(args))
    prediction = valid_predictions(args.model, [scene], predictor.predict([scene]))[0]
    prompt_type = getattr(predictor, "prompt", None)  # the prompt a text model reads; the figure's for the others
    prompt = prompt_function(prompt_type)(scene) if prompt_type else bezier_prompt(scene)
    raster = rasterize(scene)
    path = render_sample(raster, scene, prediction, prompt, args.out,
                         title=f"{args.model} on {split} {token} ({scene.target.category}, {scene.target.speed_mps:.1f} m/s)")
    say(f"wrote {path}")
    print(path, file=sys.stdout)
    return 0
