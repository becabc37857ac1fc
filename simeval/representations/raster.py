"""The CoverNet raster of a Scene: nuscenes-devkit layout, layers and colours, from the Scene alone.

`rasterize(scene)` gives the image the devkit's
`InputRepresentation(StaticLayerRasterizer, AgentBoxesWithFadedHistory, Rasterizer)`
gives for the same sample -- (500, 500, 3) uint8 RGB at 0.1 m/px, 40 m ahead,
10 m behind, 25 m left and right, heading up, the target's centre at row 400,
column 250 -- but from the `Scene` alone: no map query, no full-canvas warp.

What is copied from the devkit (nuscenes/prediction/input_representation/):
- layers in the devkit's order, each later one painting over the earlier ones
  where it is not black (`combinators.Rasterizer`): drivable area (255, 255, 255)
  with its holes cut out, pedestrian crossings (119, 136, 153), walkways
  (0, 0, 255), lanes, then agents;
- lanes as 5 px lines between consecutive 1 m poses, each segment coloured by
  the heading of its first pose relative to the target (`color_by_yaw`: HSV hue
  = heading difference + pi, so lanes along the target are cyan);
- agent boxes (`AgentBoxesWithFadedHistory`): the target red, vehicles yellow,
  humans/animals orange, objects violet (`default_colors`), one box per history
  step, oldest first, darkened with `fade_color` over the steps shown, drawn in
  `scene.agents` order with the target at `scene.target_index` (the sample's
  annotation order when the source sets it; last otherwise);
- the devkit's pixel snapping: map polygons are rounded to pixels in a 2 x max
  extent canvas and flipped (which puts the polygons' agent row at 399), lanes
  and boxes are truncated to pixels in the world-aligned canvas and rotated about
  the agent (this needs `scene.pose`); colours are truncated to integers.

Map polygons are filled straight into the uint8 agent-frame raster. Lanes and
boxes, by default (`devkit_resampling=True`), are rendered the devkit's way: into
its world-aligned 800 x 800 float canvas, rotated with its bilinear
interpolation (evaluated only near what is drawn, with OpenCV's own fixed-point
maps, see `_DevkitWarp`; lanes and boxes that cannot reach the raster are not
drawn at all; the lanes' pixels are kept per thread and reused while their segments and the rotation repeat)
and truncated -- the devkit's lane and box drawing code
bit for bit but for ~1 pixel in a million (float32 canvases where it has
float64), including the ~1 px blurred outlines and the corners its canvas
does not cover at diagonal headings. `devkit_resampling=False` draws them crisp,
directly in the agent frame on uint8: ~2-4x faster, identical when the heading
is axis-aligned, otherwise ~2-4 % of pixels differ (all on outlines).
Either way, map polygons whose vertices fall exactly on half a pixel can round
to the other side than in the devkit (its shapely transform of world
coordinates vs our agent-frame coordinates): rare on real maps, common on the
generated map's round numbers, a 1 px shift of an edge.
"""
from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from simeval.geometry import agent_to_world, wrap_angle, yaw_agent_to_world
from simeval.scene import HISTORY_HZ, Pose, Scene

Color = tuple[int, int, int]
_SHIFT = 4  # fixed-point bits of the OpenCV drawing calls: 1/16 px
_ONE = 1 << _SHIFT


@dataclass(frozen=True)
class RasterConfig:
    """Raster geometry and style; the defaults are the devkit's and the paper's.

    resolution_m_per_px: [m/px] size of a pixel.
    meters_ahead, meters_behind, meters_left, meters_right: [m] extent around the target;
        the image is (ahead + behind) / resolution rows by (left + right) / resolution columns.
    lane_thickness_px:   [px] lane line thickness (devkit: 5).
    seconds_of_history:  [s] history boxes drawn per agent, at 2 Hz (devkit default in CoverNet: 2).
    drivable_area_color, ped_crossing_color, walkway_color, target_color: RGB.
    devkit_clip:         crisp drawing only (the devkit rendering has it built in): drop
                         lanes and agents outside the devkit's world-aligned 2 x max-extent
                         canvas, as the devkit does.
    devkit_resampling:   True (default): render lanes and agents as the devkit does
                         (world-aligned float canvas, bilinear rotation, truncation), its
                         blurred outlines included. False: crisp, drawn directly in the
                         agent frame on uint8, ~2-4x faster, ~97 % of pixels as the devkit's.
    """

    resolution_m_per_px: float = 0.1
    meters_ahead: float = 40.0
    meters_behind: float = 10.0
    meters_left: float = 25.0
    meters_right: float = 25.0
    lane_thickness_px: int = 5
    seconds_of_history: float = 2.0
    drivable_area_color: Color = (255, 255, 255)
    ped_crossing_color: Color = (119, 136, 153)
    walkway_color: Color = (0, 0, 255)
    target_color: Color = (255, 0, 0)
    devkit_clip: bool = True
    devkit_resampling: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.resolution_m_per_px, (int, float, np.integer, np.floating))
                and np.isfinite(self.resolution_m_per_px) and self.resolution_m_per_px > 0):
            raise ValueError(f"RasterConfig.resolution_m_per_px: expected a positive number, got {self.resolution_m_per_px!r}")
        for name in ("meters_ahead", "meters_behind", "meters_left", "meters_right", "seconds_of_history"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float, np.integer, np.floating)) and np.isfinite(value) and value >= 0):
                raise ValueError(f"RasterConfig.{name}: expected a finite number >= 0, got {value!r}")
        if self.meters_ahead + self.meters_behind <= 0 or self.meters_left + self.meters_right <= 0:
            raise ValueError(f"RasterConfig: the raster would be empty ({self.shape})")
        if int(self.lane_thickness_px) < 1:
            raise ValueError(f"RasterConfig.lane_thickness_px: expected an integer >= 1, got {self.lane_thickness_px!r}")
        for name in ("drivable_area_color", "ped_crossing_color", "walkway_color", "target_color"):
            c = getattr(self, name)
            if len(c) != 3 or not all(0 <= v <= 255 for v in c):
                raise ValueError(f"RasterConfig.{name}: expected an RGB triple in 0..255, got {c!r}")

    @property
    def shape(self) -> tuple[int, int, int]:
        """(rows, columns, 3) of the raster."""
        res = self.resolution_m_per_px
        return (int((self.meters_ahead + self.meters_behind) / res), int((self.meters_left + self.meters_right) / res), 3)

    @property
    def patch_side_m(self) -> float:
        """[m] side of the square map patch the devkit's StaticLayerRasterizer draws: 2 x the largest extent."""
        return 2 * max(self.meters_ahead, self.meters_behind, self.meters_left, self.meters_right)

    @property
    def agent_pixel(self) -> tuple[int, int]:
        """(row, column) of the target's centre."""
        return int(self.meters_ahead / self.resolution_m_per_px), int(self.meters_left / self.resolution_m_per_px)

    @property
    def history_steps(self) -> int:
        """Past boxes drawn per agent (the devkit's int(2 Hz x seconds))."""
        return int(HISTORY_HZ * self.seconds_of_history)


DEFAULT_CONFIG = RasterConfig()


# colorsys.hsv_to_rgb at full saturation and value: which of (one, falling, rising, zero) is R, G, B in each sixth
_HUE_SECTORS = np.array([[0, 2, 3], [1, 0, 3], [3, 0, 2], [3, 1, 0], [2, 3, 0], [0, 3, 1]])


def _lane_colors_float(relative_yaw_rad: np.ndarray) -> np.ndarray:
    """(N,) headings relative to the target [rad] -> (N, 3) float RGB in 0..255, the devkit's `color_by_yaw`."""
    # devkit: angle_diff(agent, lane, 2pi) + pi, with angle_diff in [-pi, pi)
    diff = (-np.asarray(relative_yaw_rad, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi
    diff = np.where(diff > np.pi, diff - 2 * np.pi, diff)
    hue6 = (diff + np.pi) * 180 / np.pi / 360 * 6.0  # colorsys: i = int(h * 6), f = h * 6 - i
    i = np.floor(hue6).astype(int) % 6
    f = hue6 - np.floor(hue6)
    parts = np.stack([np.ones_like(f), 1.0 - f, f, np.zeros_like(f)])  # (4, N): one, falling, rising, zero
    return parts[_HUE_SECTORS[i], np.arange(len(f))[:, None]] * 255  # (N, 3)


def lane_colors(relative_yaw_rad: np.ndarray) -> np.ndarray:
    """(N,) lane headings relative to the target [rad] -> (N, 3) int RGB, the devkit's `color_by_yaw` vectorized.

    hue = (heading difference + pi) / 2pi, full saturation and value, truncated to integers
    as the devkit's float image is when it becomes uint8.
    """
    return np.floor(_lane_colors_float(relative_yaw_rad) + 1e-6).astype(int)


@functools.lru_cache(maxsize=1024)
def agent_color(category: str) -> Color:
    """The devkit's unfaded box colour for a nuScenes category name (vehicle / human, animal / object);
    cached: the same few categories recur in every raster."""
    from nuscenes.prediction.input_representation.agents import default_colors  # imported on use: ~2 s

    try:
        return default_colors(category)
    except ValueError:
        raise ValueError(f"rasterize: no raster colour for agent category {category!r}; "
                         "expected a nuScenes name containing 'vehicle', 'human', 'animal' or 'object'") from None


@functools.lru_cache(maxsize=4096)
def _faded(color: Color, step: int, steps: int) -> tuple[float, float, float]:
    """The devkit's `fade_color` (cached: the same few colours and step counts recur in every raster)."""
    from nuscenes.prediction.input_representation.agents import fade_color  # imported on use: ~2 s

    return tuple(fade_color(color, step, steps))


def _floor_color(color) -> Color:
    return tuple(int(np.floor(float(c) + 1e-6)) for c in color)


class _Frame:
    """Pixel geometry of one raster: the devkit's snapping, rotation and crop for one target pose."""

    def __init__(self, pose: Pose, config: RasterConfig) -> None:
        res = config.resolution_m_per_px
        self.res = res
        self.rows, self.cols = config.shape[:2]
        self.agent_row, self.agent_col = config.agent_pixel
        # devkit canvas: side 2 * max extent, the agent at its centre
        self.half = int(config.patch_side_m / res) / 2
        self.yaw = pose.yaw_rad
        self.world_rot = Pose(0.0, 0.0, pose.yaw_rad)  # agent frame -> world offsets from the target
        self.angle_deg = (np.pi / 2 + np.sign(-self.yaw) * np.abs(self.yaw)) * 180 / np.pi  # devkit angle_of_rotation
        self.rot = cv2.getRotationMatrix2D((self.half, self.half), self.angle_deg, 1)[:, :2]  # (2, 2)

    def snapped_offsets(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) agent-frame points -> (N, 2) integer pixel offsets (col, row) from the target in the devkit's world-aligned canvas."""
        d = agent_to_world(xy, self.world_rot)
        col = np.trunc(self.half + d[:, 0] / self.res) - self.half
        row = np.trunc(self.half - d[:, 1] / self.res) - self.half
        return np.stack([col, row], axis=1)

    def to_image(self, offsets: np.ndarray) -> np.ndarray:
        """(N, 2) world-aligned pixel offsets (col, row) -> (N, 2) fixed-point raster coordinates (x, y) for OpenCV."""
        uv = offsets @ self.rot.T + (self.agent_col, self.agent_row)
        return np.round(uv * _ONE).astype(np.int32)

    def shifted(self, margin: int) -> "_Frame":
        """The same frame on a canvas `margin` px larger on every side."""
        out = object.__new__(_Frame)
        out.__dict__.update(self.__dict__)
        out.rows, out.cols = self.rows + 2 * margin, self.cols + 2 * margin
        out.agent_row, out.agent_col = self.agent_row + margin, self.agent_col + margin
        return out

    def map_polygon(self, ring: np.ndarray) -> np.ndarray:
        """(N, 2) agent-frame ring -> int32 (x, y) pixels in the unflipped static canvas (the devkit's rounding)."""
        col = np.round(ring[:, 0] / self.res + self.half) - self.half + self.agent_col
        row_unflipped = np.round(ring[:, 1] / self.res + self.half) - self.half
        # final row = agent_row - 1 - row_unflipped; the canvas is flipped afterwards
        return np.stack([col, row_unflipped + self.rows - self.agent_row], axis=1).astype(np.int32)

    def canvas_mask(self) -> np.ndarray | None:
        """uint8 mask of the raster pixels inside the devkit's world-aligned canvas, or None when it covers them all."""
        side = 2 * self.half
        corners = np.array([[0, 0], [side - 1, 0], [side - 1, side - 1], [0, side - 1]], dtype=np.float64) - self.half
        uv = corners @ self.rot.T + (self.agent_col, self.agent_row)
        crop = np.array([[0, 0], [self.cols - 1, 0], [self.cols - 1, self.rows - 1], [0, self.rows - 1]], dtype=np.float64)
        src = (crop - (self.agent_col, self.agent_row)) @ self.rot + self.half  # a rotation: inverse = transpose
        if np.all((src >= 0) & (src <= side - 1)):
            return None
        mask = np.zeros((self.rows, self.cols), np.uint8)
        cv2.fillPoly(mask, [np.round(uv * _ONE).astype(np.int32)], 255, lineType=cv2.LINE_8, shift=_SHIFT)
        return mask


MAP_LAYERS_KEPT = 4  # map layers kept per thread, by their pixel polygons: a highway episode draws one


def _draw_map(scene: Scene, frame: _Frame, config: RasterConfig) -> np.ndarray:
    """A new (rows, cols, 3) uint8 image of the static layer (drivable area less its holes, crossings, walkways),
    filled from the map polygons rounded to pixels. It depends on nothing else: a raster whose rounded polygons are
    those of one drawn before (every replan of an ego driving along a straight road) copies that one's layer
    instead, the same pixels."""
    layers = scene.map
    polygons = [(color, frame.map_polygon(ring))
                for rings, color in ((layers.drivable_area, config.drivable_area_color), (layers.drivable_holes, (0, 0, 0)),
                                     (layers.ped_crossings, config.ped_crossing_color), (layers.walkways, config.walkway_color))
                for ring in rings]
    key = (config.shape, tuple((tuple(color), poly.shape, poly.tobytes()) for color, poly in polygons))

    def draw() -> np.ndarray:
        canvas = np.zeros(config.shape, np.uint8)
        for color, poly in polygons:  # one call each: a multi-contour fillPoly is even-odd and would empty overlaps
            cv2.fillPoly(canvas, [poly], color)
        return canvas[::-1].copy()

    return _kept_layer(_map_layers(), key, draw, MAP_LAYERS_KEPT).copy()


def _kept_layers(name: str) -> dict:
    """This thread's kept layers of one kind (`name`), least recently drawn first."""
    kept = getattr(_CANVAS_CACHE, name, None)
    if kept is None:
        kept = {}
        setattr(_CANVAS_CACHE, name, kept)
    return kept


def _map_layers() -> dict:
    """This thread's kept map layers, least recently drawn first."""
    return _kept_layers("map_layers")


def _kept_layer(kept: dict, key: tuple, draw: Callable[[], Any], limit: int) -> Any:
    """The layer kept in `kept` under `key`, else `draw()`'s, kept there; at most `limit` kept, the least recently
    drawn dropped first."""
    layer = kept.pop(key, None)
    if layer is None:
        layer = draw()
        while len(kept) >= limit:
            kept.pop(next(iter(kept)))  # the least recently drawn
    kept[key] = layer  # most recently drawn last
    return layer


def _segment_yaws(points: np.ndarray) -> np.ndarray:
    """(N - 1,) [rad] direction of each segment of a (N, 2) polyline."""
    d = np.diff(points, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def _lane_segments(scene: Scene, frame: _Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lane lines as the devkit draws them: (K, 2) start and end pixels (col, row) in its world-aligned canvas
    (integers), and (K,) headings [rad] of each segment's first pose relative to the target, which
    `_lane_colors_float` colours them by (the caller, once it has dropped the segments it will not draw);
    lanes in scene order."""
    lanes = scene.nearby_lanes
    if not lanes:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
    points = np.concatenate([lane.points for lane in lanes])  # (N, 2) every pose
    px = frame.snapped_offsets(points) + frame.half
    last = np.cumsum([len(lane.points) for lane in lanes]) - 1  # each lane's last pose: no segment starts there
    first = np.ones(len(px), bool)
    first[last] = False
    starts = np.flatnonzero(first)
    if any(lane.yaw_rad is not None for lane in lanes):
        yaws = np.concatenate([lane.yaw_rad[:-1] if lane.yaw_rad is not None else _segment_yaws(lane.points)
                               for lane in lanes])
    else:  # every lane's segment directions in one pass (those across two lanes' joins left out by `starts`)
        yaws = _segment_yaws(points)[starts]
    return px[starts], px[starts + 1], wrap_angle(yaws - np.pi / 2)


def _box_points(center: np.ndarray, size: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
    """`cv2.boxPoints` for many boxes at once, in its float32 arithmetic: (B, 2), (B, 2), (B,) -> (B, 4, 2)."""
    c = center.astype(np.float32)
    w, h = size[:, 0].astype(np.float32), size[:, 1].astype(np.float32)
    theta = angle_deg.astype(np.float32).astype(np.float64) * np.pi / 180.0
    b = np.cos(theta).astype(np.float32) * np.float32(0.5)
    a = np.sin(theta).astype(np.float32) * np.float32(0.5)
    p0 = np.stack([c[:, 0] - a * h - b * w, c[:, 1] + b * h - a * w], 1)
    p1 = np.stack([c[:, 0] + a * h - b * w, c[:, 1] - b * h - a * w], 1)
    return np.stack([p0, p1, np.float32(2) * c - p0, np.float32(2) * c - p1], 1)


def _agent_boxes(scene: Scene, frame: _Frame, config: RasterConfig) -> tuple[np.ndarray, list]:
    """Every agent's boxes as the devkit's `draw_agent_boxes` draws them: (B, 4, 2) integer corners (col, row)
    in its world-aligned canvas and B float colours, each track oldest first and faded, the target at
    `scene.target_index` (last when None)."""
    steps = config.history_steps
    t = scene.target
    tracks = [(agent_color(a.category), a.xy, a.yaw_rad, a.past_xy, a.past_yaw_rad, a.length_m, a.width_m)
              for a in scene.agents]
    at = len(tracks) if scene.target_index is None else scene.target_index
    tracks.insert(at, (tuple(config.target_color), np.zeros(2), np.pi / 2, t.past_xy, t.past_yaw_rad, t.length_m, t.width_m))
    xy, yaw, size, colors = [], [], [], []
    for base, xy_now, yaw_now, past_xy, past_yaw, length_m, width_m in tracks:
        keep = min(steps, len(past_xy))
        n = keep + 1
        xy += [past_xy[len(past_xy) - keep:], xy_now[None]]
        yaw += [past_yaw[len(past_yaw) - keep:], (yaw_now,)]
        size += [(length_m, width_m)] * n
        colors += [_faded(base, i, n - 1) for i in range(n)] if n > 1 else [base]
    xy, size = np.concatenate(xy), np.array(size, dtype=np.float64) / frame.res
    yaw_world = yaw_agent_to_world(np.concatenate(yaw), Pose(0.0, 0.0, frame.yaw))
    centers = frame.snapped_offsets(xy) + frame.half  # the devkit's convert_to_pixel_coords
    corners = np.trunc(_box_points(centers, size, -yaw_world * 180 / np.pi)).astype(np.float64)  # np.intp
    return corners, colors


def _overlay(image: np.ndarray, layer: np.ndarray, mask: np.ndarray | None = None) -> None:
    """The devkit's combinator: `layer` replaces `image` where its grey value is not 0 (and `mask` is set)."""
    drawn = cv2.threshold(cv2.cvtColor(layer, cv2.COLOR_BGR2GRAY), 0, 255, cv2.THRESH_BINARY)[1]
    cv2.copyTo(layer, drawn if mask is None else cv2.bitwise_and(drawn, mask), image)


def _reaching(p0: np.ndarray, p1: np.ndarray, frame: _Frame, thickness: int) -> np.ndarray:
    """(K,) bool: which of the K lines from p0 to p1 (fixed-point raster coordinates, (K, 2)) can touch the
    raster when drawn `thickness` px thick (their bounding box, grown by thickness + 2 px, meets it)."""
    pad = (thickness + 2) * _ONE
    lo = np.minimum(p0, p1)
    hi = np.maximum(p0, p1)
    return (hi[:, 0] >= -pad) & (lo[:, 0] <= frame.cols * _ONE + pad) & (hi[:, 1] >= -pad) & (lo[:, 1] <= frame.rows * _ONE + pad)


def _segment_runs(p0: np.ndarray, p1: np.ndarray, colors: np.ndarray, frame: _Frame, thickness: int):
    """Yield (points (M, 2), colour) polylines: consecutive segments that join end to start and share a colour.

    OpenCV draws a polyline as its segments with a round cap at every vertex, exactly
    the pixels of the separate `cv2.line` calls when the colour is the same, at a
    fraction of the calls. Segments that cannot touch the raster are dropped first.
    """
    idx = np.flatnonzero(_reaching(p0, p1, frame, thickness))
    if len(idx) == 0:
        return
    p0, p1, colors = p0[idx], p1[idx], colors[idx]
    joined = (idx[1:] == idx[:-1] + 1) & (p1[:-1] == p0[1:]).all(1) & (colors[1:] == colors[:-1]).all(1)
    breaks = np.concatenate([[0], np.flatnonzero(~joined) + 1, [len(idx)]])
    for a, b in zip(breaks[:-1].tolist(), breaks[1:].tolist()):
        yield np.concatenate([p0[a:b], p1[b - 1:b]]), colors[a].tolist()


def _joined(p0: np.ndarray, p1: np.ndarray) -> list[np.ndarray]:
    """(M, 2) polylines of the K segments p0 -> p1 ((K, 2) each), a segment joined to the one before where it
    starts at that one's end: OpenCV draws a polyline as its segments with a round cap at every vertex, the pixels
    of the segments drawn one by one in one colour."""
    breaks = _color_runs(p0, p1)
    return [np.concatenate([p0[a:b], p1[b - 1:b]]) for a, b in zip(breaks[:-1], breaks[1:])]


def _visible(pixels: np.ndarray) -> np.ndarray:
    """(P,) bool of (P, 3) uint8 pixels: grey value > 0 by the devkit combinator's own cv2.COLOR_BGR2GRAY, i.e.
    where it lets a foreground pixel replace the background (the pixels as one (1, P) row: one call, ~10x a
    (P, 1) column, whose rows OpenCV converts one by one; each pixel's grey is the same either way)."""
    return cv2.cvtColor(np.ascontiguousarray(pixels).reshape(1, -1, 3), cv2.COLOR_BGR2GRAY).reshape(-1) > 0


def _draw_crisp_layers(target: np.ndarray, frame: _Frame, starts: np.ndarray, ends: np.ndarray, colors: np.ndarray,
                       corners: np.ndarray, box_colors, thickness: int) -> None:
    """Lane segments and boxes (devkit canvas pixels) drawn crisp into the agent-frame raster, 1/16 px vertices."""
    if len(starts):
        for run, color in _segment_runs(frame.to_image(starts - frame.half), frame.to_image(ends - frame.half),
                                        np.floor(colors + 1e-6).astype(int), frame, thickness):
            cv2.polylines(target, [run], False, color, thickness=thickness, lineType=cv2.LINE_8, shift=_SHIFT)
    polys = frame.to_image(corners.reshape(-1, 2) - frame.half).reshape(-1, 4, 2)
    for poly, color in zip(polys, box_colors):
        cv2.fillPoly(target, [poly], _floor_color(color), lineType=cv2.LINE_8, shift=_SHIFT)


def _draw_crisp(image: np.ndarray, scene: Scene, frame: _Frame, config: RasterConfig) -> None:
    """Lanes and agents straight into the agent-frame raster (uint8, 1/16 px vertices)."""
    mask = frame.canvas_mask() if config.devkit_clip else None
    target = image if mask is None else np.zeros_like(image)
    starts, ends, yaws = _lane_segments(scene, frame)
    corners, box_colors = _agent_boxes(scene, frame, config)
    _draw_crisp_layers(target, frame, starts, ends, _lane_colors_float(yaws), corners, box_colors,
                       int(config.lane_thickness_px))
    if mask is not None:
        _overlay(image, target, mask)


class _DevkitWarp:
    """The devkit's rotation of its world-aligned canvas into the raster (`cv2.warpAffine`, bilinear, then
    a crop and `astype(uint8)`), evaluated only at the raster pixels that can be non-zero.

    cv2.warpAffine maps destination pixel (x, y) to the source in fixed point -- X = (round((m1 y + m2)
    1024) + 16 + round(m0 x 1024)) >> 5, the same for Y, i.e. 1/32 px -- and hands those maps to
    cv2.remap. We build the same maps for the chosen pixels only and call cv2.remap on them: the
    devkit's values bit for bit (checked against cv2.warpAffine in the tests) for a fraction of the work.
    """

    def __init__(self, frame: _Frame) -> None:
        self.side = int(2 * frame.half)
        self.rows, self.cols = frame.rows, frame.cols
        matrix = cv2.getRotationMatrix2D((frame.half, frame.half), frame.angle_deg, 1)
        # keep the devkit's destination numbering: it warps the whole canvas, then crops columns
        # first_col.. (OpenCV rounds per column, so folding the crop into the matrix would move pixels)
        self.first_col = int(frame.half - frame.agent_col)
        if self.first_col < 0:  # only for extents unlike the devkit's
            matrix[0, 2] -= self.first_col
            self.first_col = 0
        matrix[1, 2] += frame.agent_row - frame.half  # 0 with the default extents
        m = matrix.reshape(-1).copy()  # cv2.warpAffine's inversion, operation for operation
        det = m[0] * m[4] - m[1] * m[3]
        det = 1.0 / det if det != 0 else 0.0
        a11, a22 = m[4] * det, m[0] * det
        m[0], m[1], m[3], m[4] = a11, m[1] * -det, m[3] * -det, a22
        m[2], m[5] = -m[0] * m[2] - m[1] * m[5], -m[3] * m[2] - m[4] * m[5]
        xs = np.arange(self.first_col, self.first_col + self.cols, dtype=np.float64)
        ys = np.arange(self.rows, dtype=np.float64)
        self.adelta = np.rint(m[0] * xs * 1024).astype(np.int32)
        self.bdelta = np.rint(m[3] * xs * 1024).astype(np.int32)
        self.x0 = np.rint((m[1] * ys + m[2]) * 1024).astype(np.int32) + 16
        self.y0 = np.rint((m[4] * ys + m[5]) * 1024).astype(np.int32) + 16

    def sample(self, canvas: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(P, 3) uint8: the devkit's warped, truncated value of `canvas` at raster pixels (rows, cols)."""
        # the same integer arithmetic in place: no temporary (P,) arrays beyond the two gathers
        big_x = self.x0[rows]
        big_x += self.adelta[cols]
        big_x >>= 5
        big_y = self.y0[rows]
        big_y += self.bdelta[cols]
        big_y >>= 5
        n = len(rows)
        width = 1024  # remap wants maps under 32767 wide: lay the P pixels out as (ceil(P / 1024), 1024)
        padded = n + -n % width
        xy = np.empty((padded, 2), np.int16)
        xy[n:] = -10  # the padding samples outside the canvas
        np.right_shift(big_x, 5, out=xy[:n, 0], casting="unsafe")
        np.right_shift(big_y, 5, out=xy[:n, 1], casting="unsafe")
        alpha = np.zeros(padded, np.uint16)
        big_y &= 31
        big_y <<= 5
        big_x &= 31
        big_y |= big_x  # (y & 31) * 32 + (x & 31)
        alpha[:n] = big_y
        out = cv2.remap(canvas, xy.reshape(-1, width, 2), alpha.reshape(-1, width), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return out.reshape(-1, canvas.shape[2])[:n].astype(np.uint8)


def _color_runs(p0: np.ndarray, p1: np.ndarray, colors: np.ndarray | None = None) -> list[int]:
    """Boundaries of the runs of consecutive lane segments that join end to start and share a colour (None: all of
    one colour): run k is segments breaks[k] .. breaks[k + 1]."""
    if len(p0) == 0:
        return []
    joined = (p1[:-1] == p0[1:]).all(1)
    if colors is not None:
        joined &= (colors[1:] == colors[:-1]).all(1)
    return np.concatenate([[0], np.flatnonzero(~joined) + 1, [len(p0)]]).astype(int).tolist()


def _draw_color_runs(canvas: np.ndarray, p0: np.ndarray, p1: np.ndarray, colors: np.ndarray, breaks: list[int],
                     thickness: int) -> None:
    """Lane segments (integer canvas pixels) as the devkit's `cv2.line` calls draw them, each run of joined
    segments of one colour as one polyline (the same pixels: a round cap at every vertex)."""
    p0i, p1i = p0.astype(np.int32), p1.astype(np.int32)
    starts, ends, color_list = p0i.tolist(), p1i.tolist(), colors.tolist()
    for a, b in zip(breaks[:-1], breaks[1:]):
        if b - a == 1:
            cv2.line(canvas, starts[a], ends[a], color_list[a], thickness=thickness)
        else:
            run = np.concatenate([p0i[a:b], p1i[b - 1:b]])
            cv2.polylines(canvas, [run], False, color_list[a], thickness=thickness)


def _run_boxes(p0: np.ndarray, p1: np.ndarray, breaks: list[int], thickness: int, side: int) -> list[list[int]]:
    """[x0, y0, x1, y1] canvas rectangles holding every pixel each run draws: what is cleared afterwards (lanes
    are thin lines spread over the canvas: their rectangles cover a fraction of its bounding box)."""
    if len(p0) == 0:
        return []
    lo = np.minimum.reduceat(np.minimum(p0, p1), breaks[:-1]).astype(int) - thickness - 2
    hi = np.maximum.reduceat(np.maximum(p0, p1), breaks[:-1]).astype(int) + thickness + 3
    return np.clip(np.concatenate([lo, hi], axis=1), 0, side).tolist()


_REACH = np.ones((7, 7), np.uint8)  # [px] crisp footprint -> every pixel the bilinear rotation can reach
LANE_LAYERS_KEPT = 4  # lane layers kept per thread, by everything they are drawn from: a highway episode repeats one


def _lane_layer(frame: _Frame, warp: _DevkitWarp, lanes: np.ndarray, starts: np.ndarray, ends: np.ndarray,
                yaws: np.ndarray, thickness: int) -> tuple[np.ndarray, np.ndarray]:
    """The lanes as the devkit renders them, as what the combinator writes: (Q,) flat raster pixel indices and
    their (Q,) 3-byte values. The pixels depend only on the segments, their headings, the rotation and the
    raster geometry: a replan whose segments and rotation are those of one drawn before (an ego driving straight
    along a straight road, its lanes snapped to the same pixels) takes that one's, the same bytes."""
    key = (frame.rows, frame.cols, frame.agent_row, frame.agent_col, frame.half, frame.angle_deg, thickness,
           starts.tobytes(), ends.tobytes(), yaws.tobytes())
    return _kept_layer(_kept_layers("lane_layers"), key,
                       lambda: _draw_lanes(frame, warp, lanes, starts, ends, yaws, thickness), LANE_LAYERS_KEPT)


def _draw_lanes(frame: _Frame, warp: _DevkitWarp, lanes: np.ndarray, starts: np.ndarray, ends: np.ndarray,
                yaws: np.ndarray, thickness: int) -> tuple[np.ndarray, np.ndarray]:
    """`_lane_layer` drawn: into the world-aligned float canvas `lanes` (handed back black), rotated bilinearly
    where the crisp drawing, on a canvas 3 px larger all round (a line just outside the raster still blurs into
    it) grown by 3 px, says something can be."""
    margin = _REACH.shape[0] // 2
    shifted = frame.shifted(margin)
    # lane segments that cannot reach that larger canvas cannot change a sampled pixel: not drawn at all
    p0, p1 = shifted.to_image(starts - frame.half), shifted.to_image(ends - frame.half)
    near = _reaching(p0, p1, shifted, thickness)
    starts, ends, colors = starts[near], ends[near], _lane_colors_float(yaws[near])
    mask = np.zeros((shifted.rows, shifted.cols), np.uint8)
    # one colour: every segment in one call, joined into polylines (the same pixels, a fraction of the arrays)
    cv2.polylines(mask, _joined(p0[near], p1[near]), False, 255, thickness=thickness, lineType=cv2.LINE_8,
                  shift=_SHIFT)
    # dilate and scan only the lanes' bounding rectangle (grown by more than the line and the dilation reach):
    # nothing outside it is drawn, so the same pixels in the same (row-major) order
    tips = np.concatenate([p0[near], p1[near]]) / _ONE  # (2K, 2) x, y of every segment end
    pad = thickness + margin + 2
    x0, y0 = np.maximum(np.floor(tips.min(axis=0)).astype(int) - pad, 0) if len(tips) else (0, 0)
    x1, y1 = np.minimum(np.ceil(tips.max(axis=0)).astype(int) + pad + 1, (shifted.cols, shifted.rows)) if len(tips) else (0, 0)
    grown = np.zeros_like(mask)
    if x1 > x0 and y1 > y0:
        grown[y0:y1, x0:x1] = cv2.dilate(mask[y0:y1, x0:x1], _REACH)
    grown[:margin], grown[-margin:], grown[:, :margin], grown[:, -margin:] = 0, 0, 0, 0
    rows, cols = _nonzero(grown[y0:y1, x0:x1], margin - x0, margin - y0)
    # OpenCV writes a colour into the float32 canvas as float32: segments whose float64 colours differ only below
    # float32's precision (a straight lane's headings differ in their last bits) draw the same values, one run
    breaks = _color_runs(starts, ends, colors.astype(np.float32))
    try:
        _draw_color_runs(lanes, starts, ends, colors, breaks, thickness)
        return _shown(warp, lanes, rows, cols, frame.cols)
    finally:  # hand the canvas back black, clearing only what was drawn
        for x0, y0, x1, y1 in _run_boxes(starts, ends, breaks, thickness, warp.side):
            lanes[y0:y1, x0:x1] = 0


def _shown(warp: _DevkitWarp, canvas: np.ndarray, rows: np.ndarray, cols: np.ndarray,
           width: int) -> tuple[np.ndarray, np.ndarray]:
    """What the devkit's combinator writes of the warped `canvas` at raster pixels (rows, cols) of a raster `width`
    columns wide: (Q,) flat pixel indices and their (Q,) 3-byte values (a void view), the pixels whose grey is not 0."""
    if not len(rows):
        return np.zeros(0, np.int64), np.zeros(0, "V3")
    values = warp.sample(canvas, rows, cols)  # (P, 3)
    shown = _visible(values)  # the combinator's test, on these pixels only
    # one 3-byte item per pixel, picked by np.compress (written by np.put): ~3x faster than a boolean index and a
    # fancy assignment of (P, 3) rows
    return np.compress(shown, rows * width + cols), np.compress(shown, values.view("V3")[:, 0])


def _draw_resampled(image: np.ndarray, scene: Scene, frame: _Frame, config: RasterConfig) -> None:
    """Lanes and agents exactly as the devkit renders them: drawn into its world-aligned 800 x 800 float
    canvas, rotated bilinearly (evaluated where the crisp drawing, grown by 3 px, says something can be),
    truncated to uint8, each layer laid over the image by the devkit's combinator."""
    warp = _DevkitWarp(frame)
    side = warp.side
    starts, ends, yaws = _lane_segments(scene, frame)
    corners, box_colors = _agent_boxes(scene, frame, config)
    lanes, agents = _canvases(side)
    pixels = image.reshape(-1).view("V3")  # (rows * cols,) view: one 3-byte item per pixel
    np.put(pixels, *_lane_layer(frame, warp, lanes, starts, ends, yaws, int(config.lane_thickness_px)))
    # Pixels the rotation can make non-zero for boxes: each box's bounding rectangle in the raster grown by 3 px.
    margin = _REACH.shape[0] // 2
    box_px = frame.to_image(corners.reshape(-1, 2) - frame.half).reshape(-1, 4, 2) / _ONE  # (B, 4, 2) x, y
    lo = np.clip(np.floor(box_px.min(axis=1)).astype(int) - margin, 0, (frame.cols, frame.rows))
    hi = np.clip(np.ceil(box_px.max(axis=1)).astype(int) + margin + 1, 0, (frame.cols, frame.rows))
    # a box whose grown rectangle misses the raster cannot change a sampled pixel: not drawn at all
    near = np.flatnonzero((hi > lo).all(axis=1))
    corners, lo, hi, box_colors = corners[near], lo[near], hi[near], [box_colors[i] for i in near.tolist()]
    mask = np.zeros((frame.rows, frame.cols), np.uint8)
    for (x0, y0), (x1, y1) in zip(lo.tolist(), hi.tolist()):
        mask[y0:y1, x0:x1] = 1
    (x0, y0), (x1, y1) = (lo.min(axis=0), hi.max(axis=0)) if len(lo) else ((0, 0), (0, 0))
    rows, cols = _nonzero(mask[y0:y1, x0:x1], -x0, -y0)  # the boxes' rectangles only
    int_corners = corners.astype(np.int32)
    try:
        for poly, color in zip(int_corners, box_colors):
            cv2.fillPoly(agents, [poly], color)
        np.put(pixels, *_shown(warp, agents, rows, cols, frame.cols))
    finally:  # hand the canvas back black, clearing only what was drawn
        for (x0, y0), (x1, y1) in zip(np.clip(int_corners.min(axis=1), 0, side).tolist(),
                                      np.clip(int_corners.max(axis=1) + 1, 0, side).tolist()):
            agents[y0:y1, x0:x1] = 0


def _nonzero(mask: np.ndarray, minus_x: int, minus_y: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows - minus_y, cols - minus_x) of the non-zero pixels of a uint8 mask, row by row (cv2.findNonZero: ~4x
    np.nonzero)."""
    found = cv2.findNonZero(mask) if mask.size else None  # (P, 1, 2) x, y or None
    if found is None:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    found = found[:, 0].astype(np.int64)
    return found[:, 1] - minus_y, found[:, 0] - minus_x


_CANVAS_CACHE = threading.local()


def _canvases(side: int) -> tuple[np.ndarray, np.ndarray]:
    """Two black (side, side, 3) float32 canvases, kept per thread: allocating and page-faulting 15 MB
    per raster costs more than drawing on it. float32 rather than the devkit's float64: the same
    values after truncation but for ~1 pixel in a million."""
    cached = getattr(_CANVAS_CACHE, "canvases", None)
    if cached is None or cached[0].shape[0] != side:
        cached = (np.zeros((side, side, 3), np.float32), np.zeros((side, side, 3), np.float32))
        _CANVAS_CACHE.canvases = cached
    return cached


def rasterize(scene: Scene, config: RasterConfig | None = None) -> np.ndarray:
    """(rows, cols, 3) uint8 RGB raster of `scene` -- (500, 500, 3) with the default config; see the module docstring."""
    if not isinstance(scene, Scene):
        raise ValueError(f"rasterize: expected a simeval.scene.Scene, got {type(scene).__name__}")
    config = DEFAULT_CONFIG if config is None else config
    if not isinstance(config, RasterConfig):
        raise ValueError(f"rasterize: config must be a RasterConfig or None, got {type(config).__name__}")
    frame = _Frame(scene.pose, config)
    image = _draw_map(scene, frame, config)
    (_draw_resampled if config.devkit_resampling else _draw_crisp)(image, scene, frame, config)
    return image
