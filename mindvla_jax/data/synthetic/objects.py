"""The boxes the cameras see in one frame: road users from the log plus the sequence's street furniture.

Object ids (the keys of the visibility record): vehicle ``id`` (< 10000), pedestrian ``PED_ID + j``, signal head
``LIGHT_ID + intersection``, speed-limit plate ``SIGN_ID + zone``, poles and gantries ``POLE_ID + n``,
construction barriers ``BARRIER_ID + closure``.
"""

from __future__ import annotations

import math

import numpy as np

from mindvla_jax.data.synthetic.render import BARRIER, LIGHT, PEDESTRIAN, POLE, SIGN, VEHICLE, Boxes
from mindvla_jax.data.synthetic.road import LANE_WIDTH, World, right_normal
from mindvla_jax.data.synthetic.simulate import SimLog

PED_ID, LIGHT_ID, SIGN_ID, POLE_ID, BARRIER_ID = 10000, 20000, 30000, 40000, 50000
GREY = (115, 115, 120)


class Furniture:
    """Static boxes of a sequence (sign plates, poles, gantries, barriers); signal heads get their state per frame."""

    def __init__(self, world: World):
        rows = []   # centre(3), yaw, half(3), colour(3), kind, extra, oid
        npole = 0

        def add(c, yaw, half, colour, kind, extra, oid):
            rows.append((*c, yaw, *half, *colour, kind, extra, oid))

        for z, zone in enumerate(world.zones):
            if zone.sign_xy is None:
                continue
            x, y = zone.sign_xy
            add((x, y, 1.3), zone.sign_heading, (0.08, 0.08, 1.3), GREY, POLE, 0, POLE_ID + npole)
            npole += 1
            add((x, y, 2.9), zone.sign_heading, (0.05, 0.8, 0.8), (150, 150, 150), SIGN, zone.limit_kmh, SIGN_ID + z)
        self.light_rows = []
        hw = world.half_width
        for it in world.intersections:
            if it.light is None:
                continue
            u = np.array([math.cos(it.heading_in), math.sin(it.heading_in)])
            r = right_normal(it.heading_in)
            road_c = it.centre                       # the crossing of the two centre lines
            head = road_c + (it.half_size + 0.5) * u + (hw / 2) * r
            pole = road_c + (it.half_size + 0.5) * u + (hw + 1.5) * r
            add((*pole, 3.4), it.heading_in, (0.15, 0.15, 3.4), GREY, POLE, 0, POLE_ID + npole)
            npole += 1
            mid = 0.5 * (head + pole)
            half_len = float(np.linalg.norm(pole - head)) / 2 + 0.3
            add((*mid, 6.6), it.heading_in, (0.1, half_len, 0.12), GREY, POLE, 0, POLE_ID + npole)
            npole += 1
            self.light_rows.append((len(rows), it))
            add((*head, 5.4), it.heading_in + math.pi, (0.3, 0.9, 1.3), (35, 35, 38), LIGHT, 0, LIGHT_ID + it.index)
        for ci, cl in enumerate(world.closures):
            d_c = cl.lane * LANE_WIDTH
            for j, (ds, dd) in enumerate(((-8.0, 1.2), (-4.0, 0.6), (0.0, 0.0))):
                s = cl.s_start + ds
                x, y = world.route.point(s, d_c + dd)
                add((x, y, 0.5), float(world.route.heading_at(s)), (0.2, 1.1, 0.5), (250, 120, 0), BARRIER, 0,
                    BARRIER_ID + ci)
            for s in np.arange(cl.s_start + 6.0, cl.s_end + 1e-9, 6.0):
                x, y = world.route.point(s, d_c - 1.3)
                add((x, y, 0.5), float(world.route.heading_at(s)) + math.pi / 2, (0.2, 1.0, 0.5), (250, 120, 0),
                    BARRIER, 0, BARRIER_ID + ci)
        a = np.array(rows, np.float64).reshape(-1, 13)
        self.base = Boxes(a[:, 0:3], a[:, 3], a[:, 4:7], a[:, 7:10].astype(np.float32), a[:, 10].astype(np.int64),
                          a[:, 11].copy(), a[:, 12].astype(np.int64))

    def at(self, t: float) -> Boxes:
        extra = self.base.extra.copy()
        for row, it in self.light_rows:
            extra[row] = it.light.state(t)
        b = self.base
        return Boxes(b.centre, b.yaw, b.half, b.colour, b.kind, extra, b.oid)


def frame_boxes(furniture: Furniture, log: SimLog, k: int, near: tuple[float, float], radius: float = 130.0) -> Boxes:
    """All boxes at log step ``k`` within ``radius`` of ``near`` (the ego)."""
    parts = [furniture.at(log.time(k))]
    alive = np.nonzero(log.veh[k, :, 5] > 0.5)[0]
    if len(alive):
        v = log.veh[k, alive]
        size = log.veh_size[alive]
        parts.append(Boxes(np.stack([v[:, 0], v[:, 1], size[:, 2] / 2], -1), v[:, 2], size / 2,
                           log.veh_colour[alive], np.full(len(alive), VEHICLE), log.veh_braking[k, alive].astype(float),
                           log.veh_id[alive]))
    m = log.ped.shape[1]
    if m:
        p = log.ped[k]
        yaw = np.arctan2(p[:, 3], p[:, 2])
        size = log.ped_size
        parts.append(Boxes(np.stack([p[:, 0], p[:, 1], size[:, 2] / 2], -1), yaw, size / 2, log.ped_colour,
                           np.full(m, PEDESTRIAN), np.zeros(m), PED_ID + np.arange(m)))
    b = Boxes(*[np.concatenate([getattr(p, f) for p in parts]) for f in
                ("centre", "yaw", "half", "colour", "kind", "extra", "oid")])
    keep = np.hypot(b.centre[:, 0] - near[0], b.centre[:, 1] - near[1]) < radius
    return Boxes(b.centre[keep], b.yaw[keep], b.half[keep], b.colour[keep], b.kind[keep], b.extra[keep], b.oid[keep])
