"""Tests of the paper's prompts (golden Figure 2 text) and of the devkit-style raster."""
from __future__ import annotations

import colorsys
from dataclasses import replace

import numpy as np
import pytest
from nuscenes.prediction.input_representation.agents import fade_color
from nuscenes.prediction.input_representation.static_layers import color_by_yaw

from simeval.geometry import bezier_points, fit_cubic_bezier, resample_polyline
from simeval.representations import (
    PromptStats, RasterConfig, bezier_prompt, bezier_prompt_from_controls, discretized_prompt, lane_colors,
    nearest_agents, prompt_lanes, prompt_stats, rasterize,
)
from simeval.scene import Lane, MapLayers, OtherAgent, Pose, Scene, TargetAgent

# The numbers printed in the paper's Figure 2.
FIG_PAST = [(0.36, -11.63), (0.27, -8.8), (0.19, -5.97), (0.09, -3.15)]
FIG_CURRENT = np.array([[0.54, -19.47], [0.53, -6.59], [0.27, 6.32], [-0.23, 19.19]])
FIG_OUTGOING = np.array([[-0.23, 19.19], [-0.71, 29.89], [-0.62, 40.59], [-0.98, 51.29]])

GOLDEN = """\
You are an expert self-driving-car model, that can predict the future trajectory for a given vehicle, while also \
incorporating its current and past states, its current and possible future lanes and also information about other \
vehicles, pedestrians, drivable areas and other important sets of features.

Task:
Please predict the future trajectory for the given vehicle for the next 6 seconds, from a set number of fixed trajectories.

Context Information:
The 2D coordinate system (x,y) is from the prediction vehicle's own frame of view.
Lane information is encoded as the 4 control points of a cubic Bezier curve. The first and last control point match \
with the beginning and end of the lane.

Prediction Vehicle:
Category: vehicle.car
Current Speed: 6.28[m/s]
Current Acceleration: 1.26[m/s²]
Current Yaw rate: 0.67[rad/s]
Past (x,y) positions in meters, sampled at 2 Hertz:
Time[s]\tx[m]\ty[m]
-2.0\t0.36\t-11.63
-1.5\t0.27\t-8.80
-1.0\t0.19\t-5.97
-0.5\t0.09\t-3.15

Current Lane Information (Bezier curve, as explained above):
x[m]\ty[m]
0.54\t-19.47
0.53\t-6.59
0.27\t6.32
-0.23\t19.19

Possible Outgoing Lane Information (Bezier curve, as explained above):
x[m]\ty[m]
-0.23\t19.19
-0.71\t29.89
-0.62\t40.59
-0.98\t51.29

Predicted trajectory number:"""


def _target(past=FIG_PAST) -> TargetAgent:
    return TargetAgent("vehicle.car", speed_mps=6.28, accel_mps2=1.26, yaw_rate_radps=0.67, length_m=4.5, width_m=1.9,
                       past_xy=np.array(past, dtype=float).reshape(-1, 2))


def _figure_scene() -> Scene:
    """The Figure 2 scene: lanes are the figure's Béziers sampled densely, so their fit gives the printed points back."""
    current = Lane("current", bezier_points(FIG_CURRENT, 3000))
    outgoing = Lane("outgoing", bezier_points(FIG_OUTGOING, 3000))
    return Scene(_target(), Pose(0.0, 0.0, np.pi / 2), current_lane=current, outgoing_lanes=(outgoing,),
                 nearby_lanes=(current, outgoing))


def test_bezier_prompt_from_controls_is_figure_2():
    assert bezier_prompt_from_controls(_target(), FIG_CURRENT, [FIG_OUTGOING]) == GOLDEN


def test_bezier_prompt_of_the_figure_scene_is_figure_2():
    assert bezier_prompt(_figure_scene(), refine=True) == GOLDEN


def test_closed_form_fit_is_close_to_the_figure():
    text = bezier_prompt(_figure_scene())  # chord-length parameters: near, not exact, on a Bézier lane
    head = GOLDEN.index("x[m]\ty[m]")
    assert text[:head] == GOLDEN[:head]
    ctrl = fit_cubic_bezier(_figure_scene().current_lane.points)
    assert np.abs(ctrl - FIG_CURRENT).max() < 0.5


# The Figure 2 prompt with its two nearest agents, written by hand: a truck ahead on the lane with a full 2 s past
# and a pedestrian to the left seen for 0.5 s; a car farther behind is left out.
GOLDEN_NEIGHBOURS = GOLDEN.replace("\n\nPredicted trajectory number:", """

Other Agents Information (nearest first; heading in radians counter-clockwise from the x axis, the prediction \
vehicle's is 1.57):
Other Agent 1:
Category: vehicle.truck
Current Position (x,y): -0.20[m], 12.50[m]
Current Heading: 1.60[rad]
Current Speed: 4.00[m/s]
Past (x,y) positions in meters, sampled at 2 Hertz:
Time[s]\tx[m]\ty[m]
-2.0\t-0.10\t4.50
-1.5\t-0.12\t6.50
-1.0\t-0.15\t8.50
-0.5\t-0.18\t10.50
Other Agent 2:
Category: human.pedestrian.adult
Current Position (x,y): -14.00[m], 3.00[m]
Current Heading: 0.00[rad]
Current Speed: 1.20[m/s]
Past (x,y) positions in meters, sampled at 2 Hertz:
Time[s]\tx[m]\ty[m]
-0.5\t-14.60\t3.00

Predicted trajectory number:""")


def _neighbours_scene() -> Scene:
    truck = OtherAgent("vehicle.truck", (-0.2, 12.5), 1.6, 8.0, 2.5, speed_mps=4.0, token="truck",
                       past_xy=[(-0.1, 4.5), (-0.12, 6.5), (-0.15, 8.5), (-0.18, 10.5)], past_yaw_rad=[1.6] * 4)
    pedestrian = OtherAgent("human.pedestrian.adult", (-14.0, 3.0), -0.004, 0.7, 0.7, speed_mps=1.2, token="ped",
                            past_xy=[(-14.6, 3.0)], past_yaw_rad=[0.0])
    car = OtherAgent("vehicle.car", (3.5, -25.0), np.pi / 2, 4.5, 1.9, speed_mps=8.0, token="car")
    return replace(_figure_scene(), agents=(car, pedestrian, truck))  # scene order is not distance order


def test_bezier_prompt_with_two_neighbours_is_golden():
    assert bezier_prompt(_neighbours_scene(), refine=True, neighbours=2) == GOLDEN_NEIGHBOURS


def test_no_neighbours_is_the_figure_prompt():
    assert bezier_prompt(_neighbours_scene(), refine=True) == bezier_prompt(_neighbours_scene(), refine=True,
                                                                           neighbours=0) == GOLDEN


def test_neighbours_are_the_nearest_first_and_all_when_fewer():
    scene = _neighbours_scene()
    assert [a.token for a in nearest_agents(scene, 2)] == ["truck", "ped"]
    assert [a.token for a in nearest_agents(scene, 10)] == ["truck", "ped", "car"]
    text = bezier_prompt(scene, refine=True, neighbours=10)
    assert text.startswith(GOLDEN_NEIGHBOURS.split("\n\nPredicted")[0]) and text.count("Other Agent ") == 3
    assert "Category: vehicle.car\nCurrent Position (x,y): 3.50[m], -25.00[m]\nCurrent Heading: 1.57[rad]" in text


def test_a_new_agent_says_it_has_no_past_and_an_unknown_speed():
    scene = _neighbours_scene()
    just_seen = OtherAgent("vehicle.car", (3.0, 2.0), 4.0, 4.5, 1.9, token="new")  # no past, no speed estimate
    parked = OtherAgent("vehicle.car", (3.0, 9.0), np.pi / 2, 4.5, 1.9, token="parked", past_xy=[(3.0, 9.0)],
                        past_yaw_rad=[np.pi / 2])
    moving = OtherAgent("vehicle.car", (-3.0, 9.5), np.pi / 2, 4.5, 1.9, speed_mps=7.0, token="moving")
    text = bezier_prompt(replace(scene, agents=(just_seen, parked, moving)), neighbours=3)
    first, second, third = text.split("Other Agent ")[1:]
    assert "Current Heading: -2.28[rad]\nCurrent Speed: unknown\n" in first  # 4.0 rad wraps to (-pi, pi]
    assert first.endswith("sampled at 2 Hertz:\nNo past positions: the agent has just appeared.\n")
    assert "Current Speed: 0.00[m/s]" in second and "-0.5\t3.00\t9.00" in second  # standing still, and seen
    assert "Current Speed: 7.00[m/s]" in third and "No past positions: the agent has just appeared." in third


def test_neighbours_without_agents_say_so():
    text = bezier_prompt(_figure_scene(), refine=True, neighbours=5)
    title = ("Other Agents Information (nearest first; heading in radians counter-clockwise from the x axis, the "
             "prediction vehicle's is 1.57):")
    assert text == GOLDEN.replace("\n\nPredicted", f"\n\n{title}\nNo other agents.\n\nPredicted")


@pytest.mark.parametrize("neighbours", [-1, 2.0, True, "5"])
def test_bad_neighbour_counts_are_rejected(neighbours):
    with pytest.raises(ValueError, match="neighbours: expected a number of agents >= 0, got"):
        bezier_prompt(_figure_scene(), neighbours=neighbours)


def test_several_outgoing_lanes_get_one_table_each():
    text = bezier_prompt_from_controls(_target(), FIG_CURRENT, [FIG_OUTGOING, FIG_OUTGOING + (3.0, 0.0)])
    tail = text.split("Possible Outgoing Lane Information (Bezier curve, as explained above):\n")[1]
    assert tail.count("x[m]\ty[m]") == 2
    assert "2.77\t19.19" in tail and "-0.23\t19.19" in tail
    assert text.count("Possible Outgoing Lane Information") == 1


def _joined_scene(*outgoing_controls) -> Scene:
    """The figure scene whose outgoing lanes each join the figure's outgoing Bézier with one after it (a lane
    connector and the lane after it, as scenarios.nuscenes builds them)."""
    lanes = []
    for k, ctrl in enumerate(outgoing_controls):
        connector, after = bezier_points(FIG_OUTGOING, 3000), bezier_points(ctrl, 3000)
        lanes.append(Lane(f"connector+lane{k}", np.concatenate([connector, after]), piece_starts=(len(connector),)))
    return Scene(_target(), Pose(0.0, 0.0, np.pi / 2), current_lane=_figure_scene().current_lane,
                 outgoing_lanes=tuple(lanes))


AFTER = np.array([[-0.98, 51.29], [-1.5, 60.0], [-4.0, 68.0], [-9.0, 74.0]])  # a lane after the outgoing one
FORK = np.array([[-0.98, 51.29], [4.5, 60.0], [2.0, 68.0], [-3.0, 74.0]])  # another lane after it


def _outgoing_tables(text: str) -> str:
    return text.split("Possible Outgoing Lane Information (Bezier curve, as explained above):\n")[1].split("\n\n")[0]


def _table_text(ctrl: np.ndarray) -> str:
    return "\n".join(["x[m]\ty[m]"] + [f"{x:.2f}\t{y:.2f}" for x, y in ctrl])


def test_each_map_lane_of_a_joined_outgoing_lane_gets_its_own_bezier():
    text = bezier_prompt(_joined_scene(AFTER), refine=True)
    assert _outgoing_tables(text) == _table_text(FIG_OUTGOING) + "\n" + _table_text(AFTER)
    # the discretized prompt lists the same two lanes
    tables = discretized_prompt(_joined_scene(AFTER)).split("Possible Outgoing Lane Information")[1].split("\n\n")[0]
    assert tables.count("x[m]\ty[m]") == 2


def test_a_piece_shared_by_two_outgoing_lanes_is_written_once():
    scene = _joined_scene(AFTER, FORK)  # one lane connector, then a fork into two lanes
    current, outgoing = prompt_lanes(scene)
    np.testing.assert_array_equal(current, scene.current_lane.points)
    assert len(outgoing) == 3
    for got, want in zip(outgoing, (scene.outgoing_lanes[0].pieces + scene.outgoing_lanes[1].pieces[1:])):
        np.testing.assert_array_equal(got, want)
    text = bezier_prompt(scene, refine=True)
    assert _outgoing_tables(text) == "\n".join(_table_text(c) for c in (FIG_OUTGOING, AFTER, FORK))


@pytest.mark.parametrize("starts", [(1,), (2999,), (5, 5), (7, 3), 4, ("a",)])
def test_lane_pieces_are_checked(starts):
    with pytest.raises(ValueError, match=r"Lane\('joined'\).piece_starts: expected increasing point indices"):
        Lane("joined", np.zeros((3000, 2)), piece_starts=starts)


def test_missing_pieces_are_said_in_a_sentence():
    scene = Scene(_target(past=[]), Pose(0.0, 0.0, 0.0))
    text = bezier_prompt(scene)
    assert "No past positions: the vehicle has just appeared." in text
    assert "Time[s]" not in text
    assert "No current lane: the vehicle is not on a mapped lane." in text
    assert "No possible outgoing lane." in text
    assert text.endswith("Predicted trajectory number:")


def test_short_history_counts_back_from_the_newest():
    text = bezier_prompt(Scene(_target(past=[(0.0, -2.0), (0.0, -1.0)]), Pose(0.0, 0.0, 0.0)))
    assert "-1.0\t0.00\t-2.00\n-0.5\t0.00\t-1.00\n" in text
    assert "-2.0\t" not in text


def test_negative_zero_is_printed_as_zero():
    target = TargetAgent("vehicle.car", -0.001, 0.0, -0.004, 4.0, 2.0)
    text = bezier_prompt(Scene(target, Pose(0.0, 0.0, 0.0)))
    assert "Current Speed: 0.00[m/s]" in text and "Current Yaw rate: 0.00[rad/s]" in text and "-0.00" not in text


def test_bad_control_points_are_rejected():
    with pytest.raises(ValueError, match=r"current_lane: expected points of shape \(4, 2\)"):
        bezier_prompt_from_controls(_target(), FIG_CURRENT[:3], [])


def test_discretized_prompt_lists_points_every_metre():
    scene = _figure_scene()
    text = discretized_prompt(scene)
    assert "Lane information is encoded as the (x,y) points of the lane centre line sampled every 1 meter." in text
    section = text.split("Current Lane Information (points every 1 meter, as explained above):\n")[1].split("\n\n")[0]
    rows = section.splitlines()
    assert rows[0] == "x[m]\ty[m]"
    expected = resample_polyline(scene.current_lane.points, 1.0)
    assert len(rows) - 1 == len(expected) > 30
    got = np.array([[float(v) for v in r.split("\t")] for r in rows[1:]])
    np.testing.assert_allclose(got, expected, atol=0.005 + 1e-9)
    assert np.allclose(np.linalg.norm(np.diff(got, axis=0), axis=1)[:-1], 1.0, atol=0.02)
    # the same template otherwise
    assert text.splitlines()[:7] == GOLDEN.splitlines()[:7]
    assert len(text) > len(bezier_prompt(scene)) + 500


@pytest.fixture(scope="module")
def tokenizer():
    from transformers import AutoTokenizer

    from simeval.textmodel import minilm_path
    return AutoTokenizer.from_pretrained(minilm_path())


def test_minilm_path_holds_the_model():
    from simeval.textmodel import minilm_path
    folder = minilm_path()
    assert (folder / "tokenizer.json").is_file() and (folder / "model.safetensors").is_file()


def test_prompt_stats_with_the_real_tokenizer(tokenizer):
    scene = _figure_scene()
    prompts = [bezier_prompt(scene), discretized_prompt(scene), "short"]
    stats = prompt_stats(prompts, tokenizer, max_length=512)
    assert isinstance(stats, PromptStats)
    lengths = [len(tokenizer(p)["input_ids"]) for p in prompts]
    assert stats.count == 3 and stats.max_length == 512
    assert stats.max_tokens == max(lengths) and stats.median_tokens == float(np.median(lengths))
    assert stats.mean_tokens == pytest.approx(np.mean(lengths))
    assert stats.truncated_fraction == pytest.approx(np.mean([n > 512 for n in lengths]))
    assert lengths[2] == 3  # [CLS] short [SEP]
    assert lengths[1] > 512 > lengths[0] > 100  # the paper's point: discretized prompts overflow, Bézier ones fit
    with pytest.raises(ValueError, match="no prompts"):
        prompt_stats([], tokenizer)


# ---------------------------------------------------------------- raster

def _raster_scene(yaw=0.7, **kwargs) -> Scene:
    target = TargetAgent("vehicle.car", 5.0, 0.0, 0.0, length_m=4.0, width_m=2.0,
                         past_xy=[(0.0, -4.0), (0.0, -3.0), (0.0, -2.0), (0.0, -1.0)])
    return Scene(target, Pose(1000.0, 500.0, yaw), **kwargs)


@pytest.mark.parametrize("resampled", [True, False])
def test_raster_shape_and_target_box(resampled):
    img = rasterize(_raster_scene(), RasterConfig(devkit_resampling=resampled))
    assert img.shape == (500, 500, 3) and img.dtype == np.uint8
    assert tuple(img[400, 250]) == (255, 0, 0)
    red = (img[..., 0] == 255) & (img[..., 1] == 0) & (img[..., 2] == 0)
    rows, cols = np.nonzero(red)
    assert abs(rows.mean() - 400) <= 1.5 and abs(cols.mean() - 250) <= 1.5
    assert 35 <= rows.max() - rows.min() + 1 <= 43 and 16 <= cols.max() - cols.min() + 1 <= 23  # 4 m x 2 m
    # history boxes below the target, darker: the devkit's fade over the 4 past steps
    assert tuple(img[425, 250]) == tuple(int(v) for v in np.floor(fade_color((255, 0, 0), 3, 4)))


@pytest.mark.parametrize("resampled", [True, False])
@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_lane_straight_ahead_is_a_vertical_line_above_the_agent(yaw, resampled):
    lane = Lane("ahead", np.stack([np.zeros(41), np.arange(5.0, 46.0)], 1))
    img = rasterize(_raster_scene(yaw, nearby_lanes=(lane,)), RasterConfig(devkit_resampling=resampled))
    drawn = img.any(axis=2)
    drawn[370:, :] = False  # the target and its history
    rows, cols = np.nonzero(drawn)
    # from 5 m to the top (40 m); axis-aligned headings lose row 0 as in the devkit (its canvas ends there)
    assert rows.min() <= 1 and 340 < rows.max() < 360
    assert abs(cols.mean() - 250) < 1.5 and cols.max() - cols.min() <= 10
    assert tuple(img[200, 250]) == (0, 255, 255)  # along the target: cyan, as color_by_yaw gives


def test_lane_to_the_left_is_left_of_column_250():
    lane = Lane("left", np.stack([np.full(30, -7.0), np.arange(-5.0, 25.0)], 1))
    img = rasterize(_raster_scene(1.9, nearby_lanes=(lane,)))
    rows, cols = np.nonzero(img[:300].any(axis=2))
    assert cols.max() < 250 and abs(cols.mean() - 180) < 1.5


def test_agent_behind_is_below_row_400_and_yellow():
    other = OtherAgent("vehicle.truck", xy=(4.0, -7.0), yaw_rad=np.pi / 2, length_m=4.0, width_m=2.0)
    img = rasterize(_raster_scene(-1.0, agents=(other,)))
    yellow = (img[..., 0] == 255) & (img[..., 1] == 255) & (img[..., 2] == 0)
    rows, cols = np.nonzero(yellow)
    assert rows.min() > 400 and abs(rows.mean() - 470) < 2.5 and abs(cols.mean() - 290) < 2.5
    ped = OtherAgent("human.pedestrian.adult", xy=(5.0, 5.0), yaw_rad=0.0, length_m=0.8, width_m=0.8)
    img = rasterize(_raster_scene(agents=(ped,)))
    assert tuple(img[350, 300]) == (255, 153, 51)


def test_map_layers_in_devkit_colours_and_order():
    square = lambda x0, y0, x1, y1: [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    layers = MapLayers(drivable_area=[square(-10, -10, 10, 40)], drivable_holes=[square(6, 20, 9, 30)],
                       ped_crossings=[square(-10, 10, 10, 13)], walkways=[square(-20, -10, -10, 40)])
    img = rasterize(_raster_scene(0.3, map=layers))
    assert tuple(img[200, 200]) == (255, 255, 255)  # drivable
    assert tuple(img[150, 325]) == (0, 0, 0)  # the hole
    assert tuple(img[285, 250]) == (119, 136, 153)  # crossing over drivable
    assert tuple(img[200, 100]) == (0, 0, 255)  # walkway
    assert tuple(img[200, 30]) == (0, 0, 0)  # nothing
    assert tuple(img[400, 250]) == (255, 0, 0)  # agents on top
    overlapping = MapLayers(drivable_area=[square(-10, -10, 10, 40), square(0, 0, 20, 20)])
    img = rasterize(_raster_scene(0.3, map=overlapping))
    assert tuple(img[300, 300]) == (255, 255, 255)  # the overlap of two drivable polygons stays drivable


def test_lane_colours_are_the_devkits():
    rel = np.linspace(-np.pi, np.pi, 721)
    agent_yaw = 0.4
    expected = np.array([np.floor(np.array(color_by_yaw(agent_yaw, agent_yaw + r)) + 1e-6) for r in rel]).astype(int)
    np.testing.assert_array_equal(lane_colors(rel), expected)
    assert tuple(lane_colors(np.array([0.0]))[0]) == tuple(int(255 * c) for c in colorsys.hsv_to_rgb(0.5, 1, 1))


def test_raster_config_and_bad_input():
    cfg = RasterConfig(resolution_m_per_px=0.2, meters_ahead=20, meters_behind=10, meters_left=10, meters_right=20)
    img = rasterize(_raster_scene(), cfg)
    assert img.shape == (150, 150, 3) and cfg.agent_pixel == (100, 50)
    assert tuple(img[100, 50]) == (255, 0, 0)
    with pytest.raises(ValueError, match="resolution_m_per_px"):
        RasterConfig(resolution_m_per_px=0)
    with pytest.raises(ValueError, match="expected a simeval.scene.Scene"):
        rasterize("token_abc")
    other = OtherAgent("static.thing", xy=(0.0, 10.0), yaw_rad=0.0, length_m=1.0, width_m=1.0)
    with pytest.raises(ValueError, match="no raster colour for agent category 'static.thing'"):
        rasterize(_raster_scene(agents=(other,)))


# ---------------------------------------------------------------- raster vs the devkit's own drawing code

def _devkit_world(yaw: float, seed: int):
    """Random world-frame lanes (1 m poses) and agent tracks in the devkit's record layout."""
    from pyquaternion import Quaternion
    rng = np.random.default_rng(seed)
    ax, ay = rng.uniform(300, 1500, 2)
    lanes = {}
    for k in range(8):
        s = np.arange(0, 70.0)
        ang = rng.uniform(0, 2 * np.pi) + rng.uniform(-0.02, 0.02) * s
        pts = np.array([ax, ay]) + rng.uniform(-35, 35, 2) + np.cumsum(np.stack([np.cos(ang), np.sin(ang)], 1), 0)
        lanes[f"lane{k}"] = [(x, y, a) for (x, y), a in zip(pts, ang)]
    history = {}
    for i in range(9):
        x, y = ax + rng.uniform(-35, 35), ay + rng.uniform(-35, 35)
        h = rng.uniform(-np.pi, np.pi)
        category = ["vehicle.car", "human.pedestrian.adult", "movable_object.barrier"][i % 3]
        history[f"agent{i}"] = [{"instance_token": f"agent{i}", "category_name": category, "size": [1.9, 4.5, 1.5],
                                 "translation": [x - k * 1.5 * np.cos(h), y - k * 1.5 * np.sin(h), 0.0],
                                 "rotation": list(Quaternion(axis=[0, 0, 1], angle=h))} for k in range(4, -1, -1)]
    history["target"] = [{"instance_token": "target", "category_name": "vehicle.car", "size": [2.0, 4.6, 1.5],
                          "translation": [ax - k * 2 * np.cos(yaw), ay - k * 2 * np.sin(yaw), 0.0],
                          "rotation": list(Quaternion(axis=[0, 0, 1], angle=yaw))} for k in range(4, -1, -1)]
    return (ax, ay), lanes, history


def _devkit_raster(center, yaw, lanes, history) -> np.ndarray:
    """The devkit's lane and agent layers (StaticLayerRasterizer's lanes, AgentBoxesWithFadedHistory), combined."""
    import cv2
    from nuscenes.prediction.input_representation.agents import default_colors, draw_agent_boxes
    from nuscenes.prediction.input_representation.combinators import Rasterizer
    from nuscenes.prediction.input_representation.static_layers import draw_lanes_on_image
    from nuscenes.prediction.input_representation.utils import get_crops, get_rotation_matrix
    rows, cols = get_crops(40, 10, 25, 25, 0.1, 800)
    lanes_img = draw_lanes_on_image(np.zeros((800, 800, 3)), lanes, center, yaw, (400, 400), 0.1)
    lanes_img = cv2.warpAffine(lanes_img, get_rotation_matrix(lanes_img.shape, yaw), (800, 800)).astype("uint8")
    agents_img = np.zeros((800, 800, 3))
    draw_agent_boxes(history["target"][-1], (400.0, 400.0), history, agents_img, default_colors, 0.1)
    agents_img = cv2.warpAffine(agents_img, get_rotation_matrix(agents_img.shape, yaw), (800, 800))
    return Rasterizer().combine([lanes_img[rows, cols], agents_img[rows, cols].astype("uint8")])


def _scene_of(center, yaw, lanes, history) -> Scene:
    from pyquaternion import Quaternion

    from simeval.geometry import world_to_agent, yaw_world_to_agent
    pose = Pose(center[0], center[1], yaw)
    scene_lanes = tuple(Lane(token, world_to_agent(np.array(p)[:, :2], pose),
                             yaw_rad=yaw_world_to_agent(np.array(p)[:, 2], pose)) for token, p in lanes.items())

    def track(records):
        xy = world_to_agent(np.array([r["translation"][:2] for r in records]), pose)
        yaws = yaw_world_to_agent(np.array([Quaternion(r["rotation"]).yaw_pitch_roll[0] for r in records]), pose)
        return xy, yaws

    agents = []
    for token, records in history.items():
        if token != "target":
            xy, yaws = track(records)
            agents.append(OtherAgent(records[0]["category_name"], xy[-1], yaws[-1], 4.5, 1.9, past_xy=xy[:-1],
                                     past_yaw_rad=yaws[:-1], token=token))
    xy, yaws = track(history["target"])
    target = TargetAgent("vehicle.car", 4.0, 0.0, 0.0, 4.6, 2.0, past_xy=xy[:-1], past_yaw_rad=yaws[:-1])
    return Scene(target, pose, nearby_lanes=scene_lanes, agents=tuple(agents))


@pytest.mark.parametrize("yaw", [0.0, np.pi / 2, 0.3, -2.0, 2.9])
def test_lanes_and_boxes_match_the_devkit_drawing_code(yaw):
    center, lanes, history = _devkit_world(yaw, seed=int(abs(yaw) * 100))
    expected = _devkit_raster(center, yaw, lanes, history)
    scene = _scene_of(center, yaw, lanes, history)
    resampled = rasterize(scene)  # the default: devkit_resampling=True
    assert (resampled == expected).all(axis=2).mean() >= 0.99999  # float32 canvases vs the devkit's float64
    crisp = (rasterize(scene, RasterConfig(devkit_resampling=False)) == expected).all(axis=2)
    drawn = expected.any(axis=2)
    axis_aligned = abs(np.sin(2 * yaw)) < 1e-9
    # crisp outlines: everything but the devkit's one-pixel blur agrees
    assert crisp.mean() >= (0.999 if axis_aligned else 0.94)
    assert (crisp | ~drawn).mean() >= (0.999 if axis_aligned else 0.95)


def test_devkit_canvases_are_handed_back_black():
    """The resampled raster draws on per-thread canvases and skips lanes and boxes that cannot reach it: after
    any raster the canvases are black again, so a raster does not depend on the ones drawn before it."""
    from simeval.representations import raster

    scenes = []
    for seed, yaw in enumerate([0.3, -2.0, 2.9, np.pi / 2]):
        center, lanes, history = _devkit_world(yaw, seed=seed)  # lanes and agents in and beyond the raster
        scenes.append(_scene_of(center, yaw, lanes, history))
    alone = []
    for scene in scenes:
        raster._CANVAS_CACHE.__dict__.clear()  # fresh canvases
        alone.append(rasterize(scene))
    for scene, expected in zip(scenes[::-1], alone[::-1]):  # now each after the others, on the same canvases
        np.testing.assert_array_equal(rasterize(scene), expected)
        assert not any(canvas.any() for canvas in raster._CANVAS_CACHE.canvases)


def test_segments_of_one_float32_colour_are_drawn_as_one_line_per_segment_draws_them(monkeypatch):
    """Lane segments whose colours differ only below float32 precision (a straight lane's headings differ in their
    last bits) are drawn as one run into the float32 canvas, into which OpenCV writes the colour as float32: the
    raster of one line per segment (the devkit's drawing), bit for bit."""
    from simeval.representations import raster

    s = np.arange(0, 80.0)
    lanes = tuple(Lane(f"lane{k}", np.stack([4.0 * k - 6 + 0.013 * s, s - 12], axis=1)) for k in range(4))
    scene = Scene(TargetAgent("vehicle.car", 4.0, 0.0, 0.0, 4.6, 2.0), Pose(123.4, -56.7, 0.3), nearby_lanes=lanes)
    frame = raster._Frame(scene.pose, RasterConfig())
    starts, ends, yaws = raster._lane_segments(scene, frame)
    colors = raster._lane_colors_float(yaws)
    # the float64 colours do break the lanes into more runs than their float32 values: else this shows nothing
    assert len(raster._color_runs(starts, ends, colors.astype(np.float32))) < len(raster._color_runs(starts, ends, colors))
    ours = rasterize(scene)
    monkeypatch.setattr(raster, "_color_runs", lambda p0, p1, colors=None: list(range(len(p0) + 1)))  # a run each
    np.testing.assert_array_equal(rasterize(scene), ours)


@pytest.mark.parametrize("angle_deg", [0.0, 33.3, -71.9, 145.0])
def test_sparse_warp_is_cv2_warp_affine(angle_deg):
    """The devkit rotates with cv2.warpAffine; our sparse evaluation gives its values bit for bit."""
    import cv2

    from simeval.representations.raster import _DevkitWarp, _Frame
    rng = np.random.default_rng(1)
    canvas = np.zeros((800, 800, 3))
    for _ in range(40):
        p0, p1 = rng.integers(-50, 850, 2).tolist(), rng.integers(-50, 850, 2).tolist()
        cv2.line(canvas, p0, p1, rng.uniform(0, 255, 3).tolist(), 5)
    yaw = np.pi / 2 - np.deg2rad(angle_deg)
    frame = _Frame(Pose(0.0, 0.0, yaw), RasterConfig())
    devkit = cv2.warpAffine(canvas, cv2.getRotationMatrix2D((400, 400), frame.angle_deg, 1), (800, 800))[:500, 150:650]
    rows, cols = np.nonzero(np.ones((500, 500), bool))
    ours = _DevkitWarp(frame).sample(canvas, rows, cols).reshape(500, 500, 3)
    np.testing.assert_array_equal(ours, devkit.astype(np.uint8))


@pytest.mark.parametrize("resampled", [True, False])
def test_sparse_scenes_and_far_away_things(resampled):
    cfg = RasterConfig(devkit_resampling=resampled)
    alone = Scene(TargetAgent("vehicle.car", 0.0, 0.0, 0.0, 4.0, 2.0), Pose(-5000.0, 12000.0, 2.2))
    img = rasterize(alone, cfg)
    assert tuple(img[400, 250]) == (255, 0, 0)
    assert not img[..., 1:].any() and img[..., 0].sum() > 255 * 700  # only the (red) target, on black
    far = Lane("far", np.stack([np.linspace(-3000.0, 3000.0, 7), np.full(7, 2000.0)], 1))
    other = OtherAgent("vehicle.car", xy=(900.0, -800.0), yaw_rad=0.3, length_m=4.0, width_m=2.0)
    img2 = rasterize(_raster_scene(0.4, nearby_lanes=(far,), agents=(other,)), cfg)
    assert not img2[:300].any()  # nothing of them reaches the raster
