"""Fast top-down pictures of a `SimulatorState` with Pillow (no matplotlib).

Waymax users report 0.2-9 s per plotted frame and 70-80 s for a 9 s video.
Here every frame is drawn with `PIL.ImageDraw`:

* The roadgraph is drawn once per scenario into a world-aligned (north-up) layer
  at the supersampled resolution and cached (keyed by a checksum of the
  roadgraph arrays and the scale), so a frame only crops it.
* Each frame then draws traffic lights, boxes, plans and the SDC on the crop,
  and box-filters it down by `supersample` (anti-aliasing), then writes text
  and the scale bar at the final resolution.

Measured (2-core CPU, Pillow 13, 640 px frames, supersample 2): a synthetic
scene with 128 valid objects, 20,000 valid roadgraph points, 16 lights and a
6-plan overlay takes 6-10 ms per frame once its roadgraph layer is cached
(about 3 ms with `supersample=1`); the one-off layer build takes about 0.1 s.
The real WOMD tf.Example scene (128 objects, 20,000 points) takes 4-5 ms per
frame, so a 91-frame rollout renders in well under a second (GIF encoding adds
about 10 ms per frame). Waymax's matplotlib plots take 0.2-9 s per frame.

Coordinates: the view is centred on the SDC (or a given point), +x to the
right and +y up, `view_radius_m` metres from the centre to each image edge.
All functions take one unbatched state with numpy or jax arrays inside.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import pathlib
import zlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from waymax_lite import datatypes

# ------------------------------------------------------------------ colours
BACKGROUND = (96, 101, 110)
LANE_COLOR = (150, 156, 164)
BIKE_LANE_COLOR = (120, 170, 140)
WHITE_LINE = (235, 235, 235)
YELLOW_LINE = (240, 196, 40)
UNKNOWN_LINE = (190, 190, 190)
ROAD_EDGE = (20, 20, 22)
CROSSWALK_FILL = (255, 255, 255, 70)
CROSSWALK_LINE = (230, 230, 230)
SPEED_BUMP_FILL = (255, 140, 0, 110)
SPEED_BUMP_LINE = (255, 150, 30)
DRIVEWAY_FILL = (140, 140, 120, 80)
STOP_SIGN_COLOR = (215, 25, 32)

SDC_COLOR = (230, 40, 210)
SDC_OUTLINE = (255, 255, 255)
OBJECT_COLORS = {
    int(datatypes.ObjectType.UNSET): (170, 170, 170),
    int(datatypes.ObjectType.VEHICLE): (66, 133, 244),
    int(datatypes.ObjectType.PEDESTRIAN): (255, 165, 0),
    int(datatypes.ObjectType.CYCLIST): (52, 190, 90),
    int(datatypes.ObjectType.OTHER): (170, 170, 170),
}
OBJECT_OUTLINE = (15, 15, 20)
HEADING_COLOR = (15, 15, 20)
PLAN_COLOR = (0, 235, 255)

_TL = datatypes.TrafficLightStates
LIGHT_COLORS = {
    int(_TL.UNKNOWN): (150, 150, 150),
    int(_TL.ARROW_STOP): (230, 30, 30),
    int(_TL.STOP): (230, 30, 30),
    int(_TL.FLASHING_STOP): (230, 30, 30),
    int(_TL.ARROW_CAUTION): (250, 210, 0),
    int(_TL.CAUTION): (250, 210, 0),
    int(_TL.FLASHING_CAUTION): (250, 210, 0),
    int(_TL.ARROW_GO): (30, 210, 60),
    int(_TL.GO): (30, 210, 60),
}

_M = datatypes.MapElementIds
_BROKEN = {
    int(_M.ROAD_LINE_BROKEN_SINGLE_WHITE),
    int(_M.ROAD_LINE_BROKEN_SINGLE_YELLOW),
    int(_M.ROAD_LINE_BROKEN_DOUBLE_YELLOW),
}
_DOUBLE = {
    int(_M.ROAD_LINE_SOLID_DOUBLE_WHITE),
    int(_M.ROAD_LINE_BROKEN_DOUBLE_YELLOW),
    int(_M.ROAD_LINE_SOLID_DOUBLE_YELLOW),
    int(_M.ROAD_LINE_PASSING_DOUBLE_YELLOW),
}
_YELLOW = {9, 10, 11, 12, 13}
_POLYGON_TYPES = {
    int(_M.DRIVEWAY): (DRIVEWAY_FILL, None),
    int(_M.CROSSWALK): (CROSSWALK_FILL, CROSSWALK_LINE),
    int(_M.SPEED_BUMP): (SPEED_BUMP_FILL, SPEED_BUMP_LINE),
}

# A layer bigger than this many pixels is cropped to the SDC's surroundings.
_MAX_LAYER_PIXELS = 24_000_000
_LAYER_PAD_M = 5.0
_CACHE_SIZE = 4


# ------------------------------------------------------------- numpy views
@dataclasses.dataclass(frozen=True)
class _NpState:
    """The parts of one unbatched state that drawing needs, as numpy arrays."""

    traj: dict[str, np.ndarray]  # (A, T) each
    log: dict[str, np.ndarray]  # (A, T) each
    obj_type: np.ndarray  # (A,)
    obj_valid: np.ndarray  # (A,)
    is_sdc: np.ndarray  # (A,)
    rg: dict[str, np.ndarray]  # (R,) each
    tl: dict[str, np.ndarray]  # (L, T) each
    timestep: int
    scenario_id: str


_TRAJ_KEYS = ("x", "y", "yaw", "length", "width", "valid")


def _to_numpy(state: datatypes.SimulatorState) -> _NpState:
    batch = tuple(np.shape(state.timestep))
    if batch:
        raise ValueError(
            f"viz renders one unbatched SimulatorState, got batch dims {batch}; "
            "pick one scenario first, e.g. datatypes.unstack_state(state, 0)."
        )

    def traj(t):
        return {k: np.asarray(getattr(t, k)) for k in _TRAJ_KEYS}

    rg = state.roadgraph_points
    tl = state.log_traffic_light
    meta = state.object_metadata
    try:
        sid = datatypes.decode_scenario_id(state.scenario_id)
    except (UnicodeDecodeError, ValueError):
        sid = ""
    return _NpState(
        traj=traj(state.sim_trajectory),
        log=traj(state.log_trajectory),
        obj_type=np.asarray(meta.object_types),
        obj_valid=np.asarray(meta.is_valid),
        is_sdc=np.asarray(meta.is_sdc),
        rg={
            k: np.asarray(getattr(rg, k))
            for k in ("x", "y", "dir_x", "dir_y", "types", "ids", "valid")
        },
        tl={k: np.asarray(getattr(tl, k)) for k in ("x", "y", "state", "valid")},
        timestep=int(np.asarray(state.timestep)),
        scenario_id=sid,
    )


def _sdc_index(s: _NpState) -> int | None:
    if s.is_sdc.size == 0 or not s.is_sdc.any():
        return None
    return int(np.argmax(s.is_sdc))


# ---------------------------------------------------------- roadgraph layer
@dataclasses.dataclass(frozen=True)
class _Layer:
    """The roadgraph drawn north-up; pixel (u, v) = ((x - x0) s, (y1 - y) s)."""

    image: Image.Image | None
    x0: float
    y0: float
    x1: float
    y1: float
    scale: float  # pixels per metre (supersampled)


_LAYERS: collections.OrderedDict[tuple, _Layer] = collections.OrderedDict()


def clear_cache() -> None:
    """Forgets every cached roadgraph layer."""
    _LAYERS.clear()


def _fingerprint(rg: dict[str, np.ndarray]) -> tuple:
    crc = 0
    for k in ("x", "y", "types", "ids", "valid"):
        a = np.ascontiguousarray(rg[k])
        crc = zlib.crc32(a.tobytes(), crc)
    return (rg["x"].shape, crc)


def _polylines(rg: dict[str, np.ndarray]) -> list[np.ndarray]:
    """Index arrays of the valid line-type polylines (consecutive samples)."""
    valid = rg["valid"].astype(bool)
    n = valid.shape[0]
    if n < 2:
        return [np.array([i]) for i in np.nonzero(valid)[0]]
    xy = np.stack([rg["x"], rg["y"]], -1)
    step = np.hypot(*(xy[1:] - xy[:-1]).T)
    at_end = (rg["dir_x"][:-1] == 0) & (rg["dir_y"][:-1] == 0)
    link = (
        valid[:-1]
        & valid[1:]
        & (rg["ids"][:-1] == rg["ids"][1:])
        & (rg["types"][:-1] == rg["types"][1:])
        & ~at_end
        & (step < 5.0)
    )
    starts = np.nonzero(np.concatenate([[True], ~link]))[0]
    ends = np.concatenate([starts[1:], [n]])
    return [np.arange(a, b) for a, b in zip(starts, ends, strict=True) if valid[a]]


def _offset(pts: np.ndarray, d: float) -> np.ndarray:
    """Shifts a pixel polyline `(P, 2)` sideways by `d` pixels."""
    if len(pts) < 2:
        return pts
    tang = np.gradient(pts, axis=0)
    norm = np.hypot(tang[:, 0], tang[:, 1])[:, None]
    tang = tang / np.maximum(norm, 1e-6)
    return pts + d * np.stack([-tang[:, 1], tang[:, 0]], -1)


def _dash_runs(pts: np.ndarray, period_px: float) -> list[np.ndarray]:
    """Splits a polyline into dashes of `period_px` on, `period_px` off."""
    seg = np.hypot(*(pts[1:] - pts[:-1]).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    on = (np.floor(s / period_px) % 2) == 0
    runs, cur = [], []
    for i in range(len(pts)):
        if on[i]:
            cur.append(i)
        elif cur:
            cur.append(i)  # finish the dash at the first "off" sample
            runs.append(pts[cur])
            cur = []
    if len(cur) > 1:
        runs.append(pts[cur])
    return runs


def _draw_line(draw: ImageDraw.ImageDraw, pts: np.ndarray, fill, width: int):
    if len(pts) < 2:
        return
    flat = pts.ravel().tolist()
    draw.line(flat, fill=fill, width=width, joint="curve" if width > 2 else None)


def _build_layer(
    rg: dict[str, np.ndarray], bounds: tuple[float, float, float, float], scale: float
) -> _Layer:
    x0, y0, x1, y1 = bounds
    w = max(1, math.ceil((x1 - x0) * scale))
    h = max(1, math.ceil((y1 - y0) * scale))
    img = Image.new("RGB", (w, h), BACKGROUND)
    draw = ImageDraw.Draw(img, "RGBA")
    px = np.stack([(rg["x"] - x0) * scale, (y1 - rg["y"]) * scale], -1)
    types = rg["types"]
    valid = rg["valid"].astype(bool)

    def width_m(m: float, lo: int) -> int:
        return max(lo, round(m * scale))

    # Polygons (driveways, crosswalks, speed bumps), grouped by feature id.
    for t, (fill, outline) in _POLYGON_TYPES.items():
        sel = valid & (types == t)
        for fid in np.unique(rg["ids"][sel]):
            pts = px[sel & (rg["ids"] == fid)]
            if len(pts) >= 3:
                poly = [tuple(p) for p in pts.tolist()]
                draw.polygon(poly, fill=fill)
                if outline is not None:
                    draw.polygon(poly, outline=outline, width=width_m(0.15, 1))

    lines = _polylines(rg)
    lane_w = width_m(0.12, 1)
    line_w = width_m(0.15, 1)
    edge_w = width_m(0.45, 2)
    dash = 3.0 * scale
    gap = 0.22 * scale
    by_kind: dict[str, list[tuple[np.ndarray, int]]] = {"lane": [], "line": []}
    by_kind["edge"] = []
    for idx in lines:
        t = int(types[idx[0]])
        kind = "lane" if t in datatypes.LANE_TYPES else None
        kind = "line" if t in datatypes.ROAD_LINE_TYPES else kind
        kind = "edge" if t in (14, 15, 16) else kind
        if kind is not None:
            by_kind[kind].append((px[idx], t))
    for pts, t in by_kind["lane"]:
        color = BIKE_LANE_COLOR if t == int(_M.LANE_BIKE_LANE) else LANE_COLOR
        _draw_line(draw, pts, color, lane_w)
    for pts, t in by_kind["line"]:
        color = YELLOW_LINE if t in _YELLOW else WHITE_LINE
        color = UNKNOWN_LINE if t == int(_M.ROAD_LINE_UNKNOWN) else color
        strands = [_offset(pts, -gap), _offset(pts, gap)] if t in _DOUBLE else [pts]
        for strand in strands:
            if t in _BROKEN:
                for piece in _dash_runs(strand, dash):
                    _draw_line(draw, piece, color, line_w)
            else:
                _draw_line(draw, strand, color, line_w)
    for pts, _ in by_kind["edge"]:
        _draw_line(draw, pts, ROAD_EDGE, edge_w)

    # Stop signs: small red octagons.
    radius = max(2.0, 0.9 * scale)
    for p in px[valid & (types == int(_M.STOP_SIGN))].tolist():
        draw.regular_polygon(
            (p[0], p[1], radius), 8, fill=STOP_SIGN_COLOR, outline=(255, 255, 255)
        )
    return _Layer(img, x0, y0, x1, y1, scale)


def _rg_bounds(rg: dict[str, np.ndarray]) -> tuple[float, float, float, float] | None:
    valid = rg["valid"].astype(bool)
    if not valid.any():
        return None
    x, y = rg["x"][valid], rg["y"][valid]
    p = _LAYER_PAD_M
    return (
        float(x.min()) - p,
        float(y.min()) - p,
        float(x.max()) + p,
        float(y.max()) + p,
    )


def _intersect(a, b):
    out = (max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3]))
    return out if out[0] < out[2] and out[1] < out[3] else None


def _contains(outer, inner) -> bool:
    return (
        outer[0] <= inner[0]
        and outer[1] <= inner[1]
        and outer[2] >= inner[2]
        and outer[3] >= inner[3]
    )


def _pixels(b, scale: float) -> float:
    return (b[2] - b[0]) * (b[3] - b[1]) * scale * scale


def _get_layer(s: _NpState, window, scale: float, view_radius: float) -> _Layer:
    """Cached roadgraph layer covering (window ∩ roadgraph extent)."""
    rg_box = _rg_bounds(s.rg)
    if rg_box is None:
        return _Layer(None, 0.0, 0.0, 0.0, 0.0, scale)
    key = (_fingerprint(s.rg), round(scale, 6))
    need = _intersect(window, rg_box)
    layer = _LAYERS.get(key)
    if layer is not None:
        _LAYERS.move_to_end(key)
        have = (layer.x0, layer.y0, layer.x1, layer.y1)
        if need is None or _contains(have, need):
            return layer
    bounds = rg_box
    if _pixels(bounds, scale) > _MAX_LAYER_PIXELS:
        # Too big: keep the SDC's logged path (and this window) plus a margin.
        m = 2.0 * view_radius
        around = window
        sdc = _sdc_index(s)
        if sdc is not None and s.log["valid"][sdc].any():
            v = s.log["valid"][sdc].astype(bool)
            lx, ly = s.log["x"][sdc][v], s.log["y"][sdc][v]
            around = (
                min(window[0], lx.min() - m),
                min(window[1], ly.min() - m),
                max(window[2], lx.max() + m),
                max(window[3], ly.max() + m),
            )
        bounds = _intersect(around, rg_box) or window
        if _pixels(bounds, scale) > _MAX_LAYER_PIXELS:
            grown = (window[0] - m, window[1] - m, window[2] + m, window[3] + m)
            bounds = _intersect(grown, rg_box) or window
    layer = _build_layer(s.rg, bounds, scale)
    _LAYERS[key] = layer
    while len(_LAYERS) > _CACHE_SIZE:
        _LAYERS.popitem(last=False)
    return layer


def _crop(layer: _Layer, window, size: int) -> tuple[Image.Image, float, float]:
    """The window of the layer as a new `size`² image, and its pixel origin.

    Returns (image, ox, oy): world (x, y) is at pixel
    ((x - ox) * scale, (oy - y) * scale).
    """
    s = layer.scale
    if layer.image is None:
        return Image.new("RGB", (size, size), BACKGROUND), window[0], window[3]
    u0 = round((window[0] - layer.x0) * s)
    v0 = round((layer.y1 - window[3]) * s)
    ox = layer.x0 + u0 / s
    oy = layer.y1 - v0 / s
    lw, lh = layer.image.size
    if u0 >= 0 and v0 >= 0 and u0 + size <= lw and v0 + size <= lh:
        return layer.image.crop((u0, v0, u0 + size, v0 + size)), ox, oy
    out = Image.new("RGB", (size, size), BACKGROUND)
    a, b = max(u0, 0), max(v0, 0)
    c, d = min(u0 + size, lw), min(v0 + size, lh)
    if a < c and b < d:
        out.paste(layer.image.crop((a, b, c, d)), (a - u0, b - v0))
    return out, ox, oy


# ------------------------------------------------------------------- frame
@functools.lru_cache(maxsize=8)
def _font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType
        return ImageFont.load_default()


def _box_polygons(cx, cy, length, width, yaw) -> np.ndarray:
    """Corners FR, FL, RL, RR of boxes `(N,)` -> `(N, 4, 2)` (numpy)."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    lx = np.stack([hl, hl, -hl, -hl], -1)
    ly = np.stack([-hw, hw, hw, -hw], -1)
    gx = cx[:, None] + lx * c[:, None] - ly * s[:, None]
    gy = cy[:, None] + lx * s[:, None] + ly * c[:, None]
    return np.stack([gx, gy], -1)


def _normalize_plans(plan_xy, plan_scores):
    plans = np.asarray(plan_xy, np.float64)
    if plans.ndim == 2:
        plans = plans[None]
    if plans.ndim != 3 or plans.shape[-1] != 2:
        raise ValueError(f"plan_xy must be (H, 2) or (K, H, 2), got {plans.shape}")
    if plan_scores is None:
        weights = np.full((plans.shape[0],), 0.75)
    else:
        sc = np.asarray(plan_scores, np.float64).reshape(-1)
        if sc.shape[0] != plans.shape[0]:
            raise ValueError(
                f"plan_scores has {sc.shape[0]} entries for {plans.shape[0]} plans"
            )
        span = sc.max() - sc.min()
        weights = (sc - sc.min()) / span if span > 0 else np.ones_like(sc)
    return plans, weights


def _draw_plans(draw, plans, weights, to_px, ss: int):
    for k in np.argsort(weights, kind="stable"):
        pts = plans[k]
        pts = pts[np.isfinite(pts).all(-1)]
        if len(pts) < 2:
            continue
        w = float(weights[k])
        alpha = int(60 + 195 * w)
        width = max(1, round((1.0 + 2.5 * w) * ss))
        _draw_line(draw, to_px(pts), PLAN_COLOR + (alpha,), width)
        end = to_px(pts[-1:])[0]
        r = 1.5 * ss * (0.5 + w)
        draw.ellipse(
            (end[0] - r, end[1] - r, end[0] + r, end[1] + r),
            fill=PLAN_COLOR + (alpha,),
        )


def _nice_length(max_m: float) -> float:
    """The largest of 1, 2, 5, 10, 20, 50, ... metres not above `max_m`."""
    nice = [v for v in (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000) if v <= max_m]
    return float(nice[-1] if nice else 1)


def _render(
    s: _NpState,
    t: int,
    *,
    use_log: bool,
    plan_xy,
    plan_scores,
    extra_text: str | None,
    size_px: int,
    view_radius_m: float,
    center,
    supersample: int,
    show_header: bool,
) -> np.ndarray:
    traj = s.log if use_log else s.traj
    num_t = traj["x"].shape[-1]
    if not 0 <= t < num_t:
        raise ValueError(f"t={t} is outside [0, {num_t})")
    ss = max(1, int(supersample))
    size = int(size_px)
    big = size * ss
    scale = big / (2.0 * view_radius_m)  # supersampled pixels per metre
    sdc = _sdc_index(s)

    if isinstance(center, str):
        if center != "sdc":
            raise ValueError(f"center must be 'sdc' or (x, y), got {center!r}")
        cx = cy = None
        for src in (traj, s.log):  # fall back to the log when sim is invalid
            if sdc is not None and src["valid"][sdc, t]:
                cx, cy = float(src["x"][sdc, t]), float(src["y"][sdc, t])
                break
        if cx is None:
            vis = s.obj_valid.astype(bool) & traj["valid"][:, t].astype(bool)
            if vis.any():
                cx, cy = (
                    float(traj["x"][vis, t].mean()),
                    float(traj["y"][vis, t].mean()),
                )
            else:
                box = _rg_bounds(s.rg) or (0.0, 0.0, 0.0, 0.0)
                cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    else:
        cx, cy = (float(v) for v in np.asarray(center, np.float64).reshape(2))
    r = view_radius_m
    window = (cx - r, cy - r, cx + r, cy + r)

    layer = _get_layer(s, window, scale, view_radius_m)
    img, ox, oy = _crop(layer, window, big)
    draw = ImageDraw.Draw(img, "RGBA")

    def to_px(xy: np.ndarray) -> np.ndarray:
        return np.stack([(xy[..., 0] - ox) * scale, (oy - xy[..., 1]) * scale], -1)

    # Traffic lights at their stop points.
    tl = s.tl
    if tl["x"].size and t < tl["x"].shape[-1]:
        on = tl["valid"][:, t].astype(bool)
        pts = to_px(np.stack([tl["x"][on, t], tl["y"][on, t]], -1))
        rad = max(2.0 * ss, 1.1 * scale)
        for (u, v), st in zip(pts.tolist(), tl["state"][on, t].tolist(), strict=True):
            color = LIGHT_COLORS.get(int(st), LIGHT_COLORS[0])
            draw.ellipse(
                (u - rad, v - rad, u + rad, v + rad),
                fill=color,
                outline=(10, 10, 10),
                width=max(1, ss),
            )

    # Objects: filled rotated boxes with a heading tick; the SDC on top.
    vis = s.obj_valid.astype(bool) & traj["valid"][:, t].astype(bool)
    vis &= (traj["length"][:, t] > 0) & (traj["width"][:, t] > 0)
    idx = np.nonzero(vis)[0]
    if sdc is not None:
        idx = np.concatenate([idx[idx != sdc], idx[idx == sdc]])
    if idx.size:
        x, y = traj["x"][idx, t], traj["y"][idx, t]
        yaw = traj["yaw"][idx, t]
        length, width = traj["length"][idx, t], traj["width"][idx, t]
        # Outline = the box in the outline colour, then the box shrunk by the
        # outline width in the fill colour (two cheap scanline fills; Pillow's
        # wide polygon outlines allocate a full-size mask per polygon).
        ow = np.where(idx == sdc, 2.0 * ss, 1.0 * ss) / scale  # metres
        ow = np.minimum(ow, 0.2 * np.minimum(length, width))  # keep the fill
        outer = to_px(_box_polygons(x, y, length, width, yaw))
        inner = to_px(
            _box_polygons(
                x,
                y,
                np.maximum(length - 2 * ow, 0.0),
                np.maximum(width - 2 * ow, 0.0),
                yaw,
            )
        )
        c, sn = np.cos(yaw), np.sin(yaw)
        tick0 = to_px(np.stack([x + 0.2 * length * c, y + 0.2 * length * sn], -1))
        tick1 = to_px(np.stack([x + 0.5 * length * c, y + 0.5 * length * sn], -1))
        tick_ok = length * scale >= 6.0 * ss  # no tick on tiny boxes
        tick_w = max(ss, round(0.2 * scale))
        # Cull boxes fully outside the view.
        inside = (outer.max(1) >= 0).all(-1) & (outer.min(1) <= big).all(-1)
        types = s.obj_type[idx]
        for j in np.nonzero(inside)[0]:
            is_sdc = sdc is not None and idx[j] == sdc
            fill = SDC_COLOR if is_sdc else OBJECT_COLORS.get(int(types[j]), (170,) * 3)
            edge = SDC_OUTLINE if is_sdc else OBJECT_OUTLINE
            draw.polygon(outer[j].ravel().tolist(), fill=edge)
            draw.polygon(inner[j].ravel().tolist(), fill=fill)
            if tick_ok[j]:
                draw.line(
                    tick0[j].tolist() + tick1[j].tolist(),
                    fill=HEADING_COLOR,
                    width=tick_w,
                )

    if plan_xy is not None:
        plans, weights = _normalize_plans(plan_xy, plan_scores)
        _draw_plans(draw, plans, weights, to_px, ss)

    if ss > 1:
        img = img.reduce(ss)
    draw = ImageDraw.Draw(img, "RGBA")
    _draw_overlay(draw, s, t, size, view_radius_m, extra_text, show_header)
    return np.asarray(img)


def _draw_overlay(draw, s, t, size, view_radius_m, extra_text, show_header):
    font = _font(max(10, size // 40))
    lines = []
    if show_header:
        head = f"t={t}"
        if s.scenario_id:
            head += f"  {s.scenario_id}"
        lines.append(head)
    if extra_text:
        lines.extend(str(extra_text).splitlines())
    if lines:
        text = "\n".join(lines)
        box = draw.multiline_textbbox((6, 6), text, font=font)
        draw.rectangle(
            (box[0] - 4, box[1] - 3, box[2] + 4, box[3] + 3), fill=(0, 0, 0, 150)
        )
        draw.multiline_text((6, 6), text, fill=(255, 255, 255), font=font)
    # Scale bar, bottom left.
    ppm = size / (2.0 * view_radius_m)
    meters = _nice_length(0.25 * size / ppm)
    bar = meters * ppm
    x0, y0 = 10, size - 14
    draw.rectangle((x0 - 4, y0 - 16, x0 + bar + 40, y0 + 8), fill=(0, 0, 0, 110))
    draw.line((x0, y0, x0 + bar, y0), fill=(255, 255, 255), width=3)
    draw.line((x0, y0 - 5, x0, y0 + 4), fill=(255, 255, 255), width=2)
    draw.line((x0 + bar, y0 - 5, x0 + bar, y0 + 4), fill=(255, 255, 255), width=2)
    label = f"{meters:g} m"
    draw.text((x0 + bar + 5, y0 - 13), label, fill=(255, 255, 255), font=_font(11))


# ---------------------------------------------------------------- public API
def render_state(
    state: datatypes.SimulatorState,
    t: int | None = None,
    *,
    use_log: bool = False,
    plan_xy: Any = None,
    plan_scores: Any = None,
    extra_text: str | None = None,
    size_px: int = 640,
    view_radius_m: float = 60.0,
    center: str | Sequence[float] = "sdc",
    supersample: int = 2,
    show_header: bool = True,
) -> np.ndarray:
    """Draws one top-down frame of an unbatched state.

    6-10 ms per 640 px frame on a 2-core CPU for 128 objects and 20,000
    roadgraph points, once the scenario's roadgraph layer is cached (the first
    call per scenario and scale builds it in about 0.1 s).

    Args:
      state: one unbatched `SimulatorState` (numpy or jax arrays inside).
      t: time index to draw; defaults to `state.timestep`.
      use_log: draw `log_trajectory` instead of `sim_trajectory`.
      plan_xy: optional plan(s) in the global frame, `(H, 2)` or `(K, H, 2)`
        [m]; non-finite points are skipped.
      plan_scores: optional `(K,)` scores; a higher score draws a wider, more
        opaque line (min-max normalised; the best one is drawn on top).
      extra_text: optional text under the header (e.g. "overlap!").
      size_px: the image is `size_px` x `size_px`.
      view_radius_m: metres from the centre to each image edge.
      center: 'sdc' (the SDC at `t`, falling back to its log pose) or a world
        point `(x, y)`.
      supersample: anti-aliasing factor (1 = off).
      show_header: write "t=<t> <scenario id>" in the top-left corner.

    Returns:
      `(size_px, size_px, 3)` uint8 RGB image, +y up.

    Raises:
      ValueError: for a batched state, a bad `t`, or malformed plans.
    """
    s = _to_numpy(state)
    t = s.timestep if t is None else int(t)
    return _render(
        s,
        t,
        use_log=use_log,
        plan_xy=plan_xy,
        plan_scores=plan_scores,
        extra_text=extra_text,
        size_px=size_px,
        view_radius_m=view_radius_m,
        center=center,
        supersample=supersample,
        show_header=show_header,
    )


def render_rollout(
    state: datatypes.SimulatorState,
    *,
    t_start: int = 0,
    t_end: int | None = None,
    plans: Any = None,
    plan_scores: Any = None,
    every: int = 1,
    texts: Sequence[str | None] | Callable[[int], str | None] | None = None,
    use_log: bool = False,
    size_px: int = 640,
    view_radius_m: float = 60.0,
    center: str | Sequence[float] = "sdc",
    supersample: int = 2,
    show_header: bool = True,
) -> list[np.ndarray]:
    """Frames `t_start, t_start + every, ..., <= t_end` of a rolled-out state.

    Args:
      state: one unbatched state whose `sim_trajectory` holds the simulated
        steps `0..state.timestep`.
      t_start: first step drawn.
      t_end: last step drawn (inclusive); defaults to `state.timestep`
        (the last step of the log when `use_log`).
      plans: optional per-step plans `(T, H, 2)` or `(T, K, H, 2)` in the
        global frame; `plans[t - t_start]` is drawn at step `t` (steps past
        the end of `plans` get none).
      plan_scores: optional `(T, K)` scores, indexed like `plans`.
      every: draw every `every`-th step.
      texts: per-frame extra text, a sequence indexed like `plans` or a
        function of the step `t`.
      use_log, size_px, view_radius_m, center, supersample, show_header: as in
        `render_state`.

    Returns:
      A list of `(size_px, size_px, 3)` uint8 frames.
    """
    s = _to_numpy(state)
    if t_end is None:
        t_end = s.log["x"].shape[-1] - 1 if use_log else s.timestep
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    plans_np = None if plans is None else np.asarray(plans, np.float64)
    scores_np = None if plan_scores is None else np.asarray(plan_scores, np.float64)
    frames = []
    for t in range(int(t_start), int(t_end) + 1, int(every)):
        k = t - int(t_start)
        plan = plans_np[k] if plans_np is not None and k < len(plans_np) else None
        score = None
        if plan is not None and scores_np is not None and k < len(scores_np):
            score = scores_np[k]
        if callable(texts):
            text = texts(t)
        elif texts is not None and k < len(texts):
            text = texts[k]
        else:
            text = None
        frames.append(
            _render(
                s,
                t,
                use_log=use_log,
                plan_xy=plan,
                plan_scores=score,
                extra_text=text,
                size_px=size_px,
                view_radius_m=view_radius_m,
                center=center,
                supersample=supersample,
                show_header=show_header,
            )
        )
    return frames


def _as_uint8(image: Any) -> np.ndarray:
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        arr = np.clip(arr, 0, 255).astype(np.uint8)
    if arr.ndim != 3 or arr.shape[-1] not in (3, 4):
        raise ValueError(f"expected an (H, W, 3|4) image, got shape {arr.shape}")
    return arr


def save_png(image: Any, path: str | pathlib.Path) -> pathlib.Path:
    """Writes an `(H, W, 3)` uint8 image as PNG; returns the path."""
    path = pathlib.Path(path)
    Image.fromarray(_as_uint8(image)).save(path, format="PNG", optimize=False)
    return path


def save_gif(
    frames: Sequence[Any], path: str | pathlib.Path, fps: float = 10
) -> pathlib.Path:
    """Writes frames `(H, W, 3)` uint8 as a looping GIF; returns the path."""
    if not len(frames):
        raise ValueError("save_gif needs at least one frame")
    path = pathlib.Path(path)
    # Fast octree quantisation: ~3x quicker than Pillow's default median cut.
    images = [
        Image.fromarray(_as_uint8(f)[..., :3]).quantize(
            colors=255, method=Image.Quantize.FASTOCTREE
        )
        for f in frames
    ]
    images[0].save(
        path,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=max(20, round(1000.0 / fps)),
        loop=0,
        optimize=False,
        disposal=1,
    )
    return path


def save_mp4(
    frames: Sequence[Any], path: str | pathlib.Path, fps: float = 10
) -> pathlib.Path:
    """Writes an H.264 MP4 with `imageio-ffmpeg` (an optional dependency).

    Raises:
      ImportError: when `imageio_ffmpeg` is not installed (use `save_gif`).
    """
    try:
        import imageio_ffmpeg  # noqa: PLC0415
    except ImportError as e:
        raise ImportError(
            "save_mp4 needs the optional package imageio-ffmpeg; use save_gif"
        ) from e
    if not len(frames):
        raise ValueError("save_mp4 needs at least one frame")
    first = _as_uint8(frames[0])
    h, w = first.shape[:2]
    writer = imageio_ffmpeg.write_frames(
        str(path), (w, h), fps=fps, macro_block_size=1, pix_fmt_in="rgb24"
    )
    writer.send(None)
    for f in frames:
        writer.send(np.ascontiguousarray(_as_uint8(f)[..., :3]))
    writer.close()
    return pathlib.Path(path)


def compose_grid(
    images: Sequence[Any],
    cols: int,
    *,
    pad: int = 4,
    background: tuple[int, int, int] = (255, 255, 255),
) -> np.ndarray:
    """Tiles images row-major into a grid of `cols` columns.

    Cells take the largest image height and width; smaller images sit in the
    top-left of their cell. Returns an `(H, W, 3)` uint8 panel.
    """
    if not len(images):
        raise ValueError("compose_grid needs at least one image")
    if cols < 1:
        raise ValueError(f"cols must be >= 1, got {cols}")
    arrs = [_as_uint8(im)[..., :3] for im in images]
    ch = max(a.shape[0] for a in arrs)
    cw = max(a.shape[1] for a in arrs)
    cols = min(cols, len(arrs))
    rows = math.ceil(len(arrs) / cols)
    out = np.empty(
        (rows * ch + (rows + 1) * pad, cols * cw + (cols + 1) * pad, 3), np.uint8
    )
    out[:] = np.asarray(background, np.uint8)
    for i, a in enumerate(arrs):
        r, c = divmod(i, cols)
        y, x = pad + r * (ch + pad), pad + c * (cw + pad)
        out[y : y + a.shape[0], x : x + a.shape[1]] = a
    return out
