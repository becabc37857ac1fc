"""The paper's text prompts (Figure 2): a Bézier prompt and a discretized-lane prompt, plus token-length statistics.

The template is the figure's LaTeX turned into plain text, line for line:
`\\\\` ends a line, `\\textbf{Task}:` becomes `Task:`, blank source lines stay
blank lines, tables are tab separated (the figure mixes tabs and spaces; we use
one tab between columns) and the figure's typographic apostrophe is written as
ASCII `'`. Every number is printed with 2 decimals (the figure prints -8.8 in one
place; we print -8.80, as everywhere else), "-0.00" is printed as "0.00", and the
times of the past table keep the figure's one decimal (-2.0, -1.5, ...).

One deliberate deviation: the figure labels the yaw rate `[2π/s]`, but the value
(like every yaw rate in nuScenes) is in rad/s, so we print rad/s and label it
`[rad/s]`.

Missing pieces are said in a sentence rather than left as an empty table:
no past positions ("No past positions: the vehicle has just appeared."), no
current lane ("No current lane: the vehicle is not on a mapped lane.") and no
outgoing lane ("No possible outgoing lane."), no other agent when some are asked
for ("No other agents."). The figure's title line
"Possible Outgoing Lane Information (...)" appears once, followed by one table
per outgoing lane, each with its own `x[m] y[m]` header, as in the figure.

A lane of the prompt is one map lane, fitted by its own cubic as in the paper:
an outgoing lane that joins a lane connector and the lane after it
(`Lane.pieces`) is written as two lanes, and a piece shared by several outgoing
lanes (the connector before a fork) is written once (`prompt_lanes`).

The figure names no other agent, so a text-only model is blind to the car
ahead. `bezier_prompt(scene, neighbours=N)` adds, after the lane sections, the
N agents nearest to the target (distance of the box centres in the agent
frame, nearest first, ties in scene order): one block each with its category,
position, heading (agent frame, counter-clockwise from the x axis: the
prediction vehicle's own is 1.57) and speed, in the units and rounding above,
and its past positions like the prediction vehicle's (2 s at 2 Hz, or what
there is of it; none: "No past positions: the agent has just appeared.").
`OtherAgent.speed_mps` is 0 when the source has no estimate, which sources
that measure speed from positions have exactly when there are no past
positions: an agent with no past and speed 0 is printed "Current Speed:
unknown". N = 0 is the figure's prompt unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from simeval.geometry import LANE_RESOLUTION_M, fit_cubic_bezier, resample_polyline, wrap_angle
from simeval.scene import HISTORY_HZ, OtherAgent, Scene, TargetAgent

OPENING = (
    "You are an expert self-driving-car model, that can predict the future trajectory for a given vehicle, "
    "while also incorporating its current and past states, its current and possible future lanes and also "
    "information about other vehicles, pedestrians, drivable areas and other important sets of features."
)
TASK = ("Please predict the future trajectory for the given vehicle for the next 6 seconds, "
        "from a set number of fixed trajectories.")
FRAME_SENTENCE = "The 2D coordinate system (x,y) is from the prediction vehicle's own frame of view."
BEZIER_SENTENCE = ("Lane information is encoded as the 4 control points of a cubic Bezier curve. "
                   "The first and last control point match with the beginning and end of the lane.")
DISCRETIZED_SENTENCE = ("Lane information is encoded as the (x,y) points of the lane centre line sampled every "
                        "1 meter. The first and last point match with the beginning and end of the lane.")
BEZIER_LANE_NOTE = "(Bezier curve, as explained above)"
DISCRETIZED_LANE_NOTE = "(points every 1 meter, as explained above)"
NO_PAST = "No past positions: the vehicle has just appeared."
NO_CURRENT_LANE = "No current lane: the vehicle is not on a mapped lane."
NO_OUTGOING_LANE = "No possible outgoing lane."
AGENTS_TITLE = ("Other Agents Information (nearest first; heading in radians counter-clockwise from the x axis, "
                f"the prediction vehicle's is {np.pi / 2:.2f}):")  # the agent frame puts the target's heading at pi/2
NO_AGENTS = "No other agents."
NO_AGENT_PAST = "No past positions: the agent has just appeared."
UNKNOWN_SPEED = "unknown"


def _num(value: float) -> str:
    """A number with 2 decimals; -0.00 is printed as 0.00."""
    text = f"{float(value):.2f}"
    return "0.00" if text == "-0.00" else text


def _table(points: np.ndarray) -> list[str]:
    return ["x[m]\ty[m]"] + [f"{_num(x)}\t{_num(y)}" for x, y in points]


def _past_table(past_xy: np.ndarray, none: str) -> list[str]:
    """The `Time[s] x[m] y[m]` table of past positions (oldest first; the newest is one step before now), or the
    sentence `none` without any."""
    if len(past_xy) == 0:
        return [none]
    n = len(past_xy)
    return ["Time[s]\tx[m]\ty[m]"] + [f"{-(n - i) / HISTORY_HZ:.1f}\t{_num(x)}\t{_num(y)}" for i, (x, y) in enumerate(past_xy)]


def nearest_agents(scene: Scene, neighbours: int) -> tuple[OtherAgent, ...]:
    """The `neighbours` agents of `scene` nearest to the target (box centre distance in the agent frame), nearest
    first, ties in scene order; all of them when there are fewer."""
    if isinstance(neighbours, bool) or not isinstance(neighbours, (int, np.integer)) or neighbours < 0:
        raise ValueError(f"neighbours: expected a number of agents >= 0, got {neighbours!r}")
    distance = [float(np.hypot(*agent.xy)) for agent in scene.agents]
    order = sorted(range(len(scene.agents)), key=distance.__getitem__)  # stable: ties keep scene order
    return tuple(scene.agents[i] for i in order[:neighbours])


def _agent_lines(number: int, agent: OtherAgent) -> list[str]:
    known = len(agent.past_xy) > 0 or agent.speed_mps != 0.0  # see the module docstring
    speed = f"{_num(agent.speed_mps)}[m/s]" if known else UNKNOWN_SPEED
    return [f"Other Agent {number}:",
            f"Category: {agent.category}",
            f"Current Position (x,y): {_num(agent.xy[0])}[m], {_num(agent.xy[1])}[m]",
            f"Current Heading: {_num(wrap_angle(agent.yaw_rad))}[rad]",
            f"Current Speed: {speed}",
            f"Past (x,y) positions in meters, sampled at {HISTORY_HZ:g} Hertz:",
            *_past_table(agent.past_xy, NO_AGENT_PAST)]


def _check_points(name: str, points, exact: int | None = None) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or (exact is not None and len(arr) != exact) or len(arr) == 0:
        want = f"({exact}, 2)" if exact is not None else "(N >= 1, 2)"
        raise ValueError(f"{name}: expected points of shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf: {arr.tolist()!r}")
    return arr


def prompt_from_lane_points(target: TargetAgent, current_lane: np.ndarray | None,
                            outgoing_lanes: Sequence[np.ndarray], discretized: bool = False,
                            agents: Sequence[OtherAgent] | None = None) -> str:
    """The Figure 2 prompt for `target` with lanes given as ready-made point tables.

    current_lane:   (P, 2) [m] agent frame -- 4 Bézier control points, or the 1 m lane points
                    when discretized -- or None when the target is on no lane.
    outgoing_lanes: one (P, 2) array per possible outgoing lane.
    discretized:    False for the Bézier wording, True for the discretized-lane wording.
    agents:         the other agents to describe after the lanes, in this order (`nearest_agents`);
                    None: no such section (the figure's prompt), () a section saying there are none.
    """
    exact = None if discretized else 4
    lane_note = DISCRETIZED_LANE_NOTE if discretized else BEZIER_LANE_NOTE
    lines = [OPENING, "", "Task:", TASK, "", "Context Information:", FRAME_SENTENCE,
             DISCRETIZED_SENTENCE if discretized else BEZIER_SENTENCE, "",
             "Prediction Vehicle:",
             f"Category: {target.category}",
             f"Current Speed: {_num(target.speed_mps)}[m/s]",
             f"Current Acceleration: {_num(target.accel_mps2)}[m/s²]",
             f"Current Yaw rate: {_num(target.yaw_rate_radps)}[rad/s]",
             f"Past (x,y) positions in meters, sampled at {HISTORY_HZ:g} Hertz:"]
    lines += _past_table(target.past_xy, NO_PAST)
    lines += ["", f"Current Lane Information {lane_note}:"]
    if current_lane is None:
        lines.append(NO_CURRENT_LANE)
    else:
        lines += _table(_check_points("current_lane", current_lane, exact))
    lines += ["", f"Possible Outgoing Lane Information {lane_note}:"]
    if len(outgoing_lanes) == 0:
        lines.append(NO_OUTGOING_LANE)
    for i, lane in enumerate(outgoing_lanes):
        lines += _table(_check_points(f"outgoing_lanes[{i}]", lane, exact))
    if agents is not None:
        lines += ["", AGENTS_TITLE]
        if len(agents) == 0:
            lines.append(NO_AGENTS)
        for number, agent in enumerate(agents, start=1):
            lines += _agent_lines(number, agent)
    lines += ["", "Predicted trajectory number:"]
    return "\n".join(lines)


def bezier_prompt_from_controls(target: TargetAgent, current_ctrl: np.ndarray | None,
                                outgoing_ctrls: Sequence[np.ndarray] = (),
                                agents: Sequence[OtherAgent] | None = None) -> str:
    """The Bézier prompt from already fitted control points: current_ctrl (4, 2) or None, outgoing_ctrls [(4, 2)];
    `agents` as in `prompt_from_lane_points`."""
    return prompt_from_lane_points(target, current_ctrl, outgoing_ctrls, discretized=False, agents=agents)


def prompt_lanes(scene: Scene) -> tuple[np.ndarray | None, list[np.ndarray]]:
    """The lanes the prompts of `scene` describe, each (N >= 2, 2) [m] in the agent frame: the current lane (None
    without one) and the map lanes the target can continue on -- every piece of the outgoing lanes, in scene
    order, a piece shared by several of them once."""
    current = scene.current_lane.points if scene.current_lane is not None else None
    outgoing: dict[bytes, np.ndarray] = {}
    for lane in scene.outgoing_lanes:
        for piece in lane.pieces:
            outgoing.setdefault(piece.tobytes(), piece)
    return current, list(outgoing.values())


def bezier_prompt(scene: Scene, refine: bool | None = None, neighbours: int = 0) -> str:
    """The paper's Bézier prompt (Figure 2) for `scene`, with the `neighbours` agents nearest to the target after
    the lanes (`nearest_agents`; see the module docstring; 0: the figure's prompt).

    Each lane of `prompt_lanes` becomes the 4 control points of
    `simeval.geometry.fit_cubic_bezier` (ends fixed, inner two by least squares
    to the lane resampled at 1 m, then the curve parameters optimised where that
    misses the lane by more than 10 cm; refine=True optimises every lane, exact
    on lanes that are themselves cubic Béziers, refine=False none).
    """
    agents = nearest_agents(scene, neighbours) if neighbours else None
    current, outgoing = prompt_lanes(scene)
    fit = (lambda points: fit_cubic_bezier(points, refine=refine))
    return bezier_prompt_from_controls(scene.target, fit(current) if current is not None else None,
                                       [fit(points) for points in outgoing], agents=agents)


def discretized_prompt(scene: Scene, step_m: float = LANE_RESOLUTION_M) -> str:
    """The paper's discretized prompt: the Figure 2 template with every lane of `prompt_lanes` listed as points
    every `step_m` [m].

    Not truncated here: a text encoder truncates at its context length (512
    tokens for the paper's DistilBERT); `prompt_stats` reports how often.
    """
    current, outgoing = prompt_lanes(scene)
    return prompt_from_lane_points(scene.target, resample_polyline(current, step_m) if current is not None else None,
                                   [resample_polyline(points, step_m) for points in outgoing], discretized=True)


@dataclass(frozen=True)
class PromptStats:
    """Token-length statistics of a set of prompts under one tokenizer.

    count:              number of prompts.
    mean_tokens, median_tokens: [tokens] including the tokenizer's special tokens ([CLS], [SEP]).
    max_tokens:         [tokens] the longest prompt.
    truncated_fraction: share of prompts longer than max_length, in [0, 1].
    max_length:         [tokens] the encoder's context length the fraction refers to.
    """

    count: int
    mean_tokens: float
    median_tokens: float
    max_tokens: int
    truncated_fraction: float
    max_length: int


def prompt_stats(prompts: Iterable[str], tokenizer, max_length: int = 512) -> PromptStats:
    """Token counts of `prompts` under a Hugging Face `tokenizer` (special tokens included, nothing truncated)."""
    prompts = list(prompts)
    if not prompts:
        raise ValueError("prompt_stats: got no prompts; pass at least one string")
    bad = [i for i, p in enumerate(prompts) if not isinstance(p, str)]
    if bad:
        raise ValueError(f"prompt_stats: prompts must be strings, item {bad[0]} is {type(prompts[bad[0]]).__name__}")
    if max_length <= 0:
        raise ValueError(f"prompt_stats: max_length must be positive, got {max_length}")
    ids = tokenizer(prompts, add_special_tokens=True, truncation=False, verbose=False)["input_ids"]
    lengths = np.array([len(x) for x in ids])
    return PromptStats(count=len(prompts), mean_tokens=float(lengths.mean()), median_tokens=float(np.median(lengths)),
                       max_tokens=int(lengths.max()), truncated_fraction=float((lengths > max_length).mean()),
                       max_length=int(max_length))
