"""The ground as a raster: roads, shoulders, boxes, lane markings, stop lines and crosswalks painted with PIL.

The cameras see the ground by intersecting each pixel's ray with the plane z = 0 and looking the hit point up in
this texture (nearest neighbour), which is how the renderer "projects the ground plane". Painting once per
sequence and looking up per frame is much cheaper than evaluating road geometry per pixel.
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw

from mindvla_jax.data.synthetic.road import (ARM_LENGTH, LANE_WIDTH, SHOULDER, STOP_OFFSET, World, arms,
                                             left_normal, road_centre)

RES = 0.2        # m per texel
GRASS = (86, 120, 62)
SHOULDER_C = (118, 116, 110)
ASPHALT = (72, 72, 76)
WHITE = (235, 235, 230)
YELLOW = (225, 190, 40)


class GroundTexture:
    def __init__(self, world: World, rng: np.random.Generator):
        pts = [road_centre(world, 0.0, world.route.length, 4.0)]
        for _, start, h in arms(world):
            pts.append(start[None] + np.array([[0.0, 0.0], [math.cos(h), math.sin(h)]]) * ARM_LENGTH)
        allp = np.concatenate(pts)
        margin = 40.0
        self.x0, self.y0 = allp.min(0) - margin
        x1, y1 = allp.max(0) + margin
        self.w, self.h = int(math.ceil((x1 - self.x0) / RES)), int(math.ceil((y1 - self.y0) / RES))
        img = Image.new("RGB", (self.w, self.h), GRASS)
        self._draw = ImageDraw.Draw(img)
        self._paint(world)
        tex = np.asarray(img, np.int16).copy()
        # tiled noise: gives the ground texture (and motion) at no per-frame cost
        noise = rng.integers(-9, 10, (64, 64, 1), dtype=np.int16)
        reps = (self.h // 64 + 1, self.w // 64 + 1, 1)
        tex += np.tile(noise, reps)[: self.h, : self.w]
        self.texels = np.clip(tex, 0, 255).astype(np.uint8)
        # the texels with a one-texel grass border, flattened: a lookup clips its indices into the border
        # instead of masking the points outside (the same colours, one gather per camera and frame)
        pad = np.empty((self.h + 2, self.w + 2, 3), np.uint8)
        pad[...] = GRASS
        pad[1:-1, 1:-1] = self.texels
        self._flat = pad.reshape(-1, 3)
        del self._draw

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Colours [..., 3] (uint8) of world points ``xy [..., 2]``; grass outside the painted area."""
        c = np.floor((xy[..., 0] - self.x0) / RES).astype(np.int64)
        r = np.floor((xy[..., 1] - self.y0) / RES).astype(np.int64)
        np.clip(c, -1, self.w, out=c)
        np.clip(r, -1, self.h, out=r)
        r += 1
        r *= self.w + 2
        r += c + 1
        return self._flat[r]

    # ------------------------------------------------------------------------------------------------ painting

    def _px(self, xy) -> list[tuple[float, float]]:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return [((x - self.x0) / RES, (y - self.y0) / RES) for x, y in xy]

    def _poly(self, xy, colour) -> None:
        self._draw.polygon(self._px(xy), fill=colour)

    def _line(self, xy, colour, width_m: float) -> None:
        self._draw.line(self._px(xy), fill=colour, width=max(1, int(round(width_m / RES))))

    def _dashed(self, xy: np.ndarray, colour, width_m: float, dash: float = 3.0, gap: float = 6.0) -> None:
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        a = 0.0
        while a < s[-1]:
            b = min(a + dash, s[-1])
            sel = (s >= a) & (s <= b)
            pts = np.concatenate([[np.array([np.interp(a, s, xy[:, 0]), np.interp(a, s, xy[:, 1])])], xy[sel],
                                  [np.array([np.interp(b, s, xy[:, 0]), np.interp(b, s, xy[:, 1])])]])
            self._line(pts, colour, width_m)
            a += dash + gap

    def _road(self, centre: np.ndarray, heading: np.ndarray, lanes: int) -> None:
        """A two-way road along ``centre`` (its centre line): shoulders, carriageway and markings."""
        n = left_normal(heading)
        hw = lanes * LANE_WIDTH
        for half, colour in ((hw + SHOULDER, SHOULDER_C), (hw, ASPHALT)):
            self._poly(np.concatenate([centre + half * n, (centre - half * n)[::-1]]), colour)
        for sgn in (1.0, -1.0):
            self._line(centre + sgn * (hw - 0.1) * n, WHITE, 0.15)
            for k in range(1, lanes):
                self._dashed(centre + sgn * k * LANE_WIDTH * n, WHITE, 0.15)
        self._line(centre + 0.12 * n, YELLOW, 0.12)
        self._line(centre - 0.12 * n, YELLOW, 0.12)

    def _paint(self, world: World) -> None:
        route, lanes = world.route, world.lanes
        hw = world.half_width
        for s0, s1 in world.stretches:
            s = np.arange(s0, s1 + 1e-9, 1.0)
            self._road(route.point(s, -LANE_WIDTH / 2), route.heading_at(s), lanes)
        for _, start, h in arms(world):
            u = np.array([math.cos(h), math.sin(h)])
            c = start + np.arange(0.0, ARM_LENGTH + 1e-9, 2.0)[:, None] * u
            self._road(c, np.full(len(c), h), lanes)
        for it in world.intersections:
            c, s = math.cos(it.heading_in), math.sin(it.heading_in)
            ax, ay = np.array([c, s]), np.array([-s, c])
            b = it.half_size
            corners = [it.centre + b * (ax + ay), it.centre + b * (ax - ay), it.centre - b * (ax + ay),
                       it.centre - b * (ax - ay)]
            self._poly(corners, ASPHALT)
            self._stop_lines(world, it)
        for cw in world.crosswalks:
            self._crosswalk(world, cw.s)

    def _stop_lines(self, world: World, it) -> None:
        """A stop line across every half-road that leads into the box."""
        hw = world.half_width
        route = world.route
        d = np.array([-LANE_WIDTH / 2, hw - LANE_WIDTH / 2])
        self._line(route.point(np.full(2, it.s_stop), d), WHITE, 0.5)
        d = np.array([-LANE_WIDTH / 2, -LANE_WIDTH / 2 - hw])
        self._line(route.point(np.full(2, it.s_exit + STOP_OFFSET), d), WHITE, 0.5)
        for idx, start, h in arms(world):
            if idx != it.index:
                continue
            u = np.array([math.cos(h), math.sin(h)])
            p = start + STOP_OFFSET * u
            self._line(np.stack([p, p + hw * left_normal(h)]), WHITE, 0.5)

    def _crosswalk(self, world: World, s: float) -> None:
        route = world.route
        left, right = -LANE_WIDTH / 2 - world.half_width, world.half_width - LANE_WIDTH / 2
        for d in np.arange(left + 0.4, right - 0.3, 1.2):
            quad = route.point(np.array([s - 1.5, s + 1.5, s + 1.5, s - 1.5]), np.array([d, d, d + 0.6, d + 0.6]))
            self._poly(quad, WHITE)
