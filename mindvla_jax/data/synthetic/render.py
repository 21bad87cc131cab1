"""Numpy camera rendering: each WOD camera is a pinhole view from the ego, ray cast against the ground and boxes.

Camera model (written into ``CameraCalibration``, WOD conventions): the camera frame has x along the optical
axis, y left, z up; a point ``(x, y, z)`` in it projects to ``u = c_u - f_u y / x``, ``v = c_v - f_v z / x``
(pixels, u right, v down). All cameras sit at ``MOUNT`` on the roof, pitched down by ``PITCH``, with a
horizontal field of view of ``HFOV``; their yaw is the WOD camera's direction (FRONT 0 deg, FRONT_LEFT +45,
SIDE_LEFT +90, REAR_LEFT +135, REAR 180, and the mirror images on the right). The extrinsic is
``[R | t]`` camera -> vehicle with ``R = Rz(yaw) Ry(PITCH)``.

Rendering: every pixel's ray (``supersample``^2 rays per pixel, averaged) first hits the ground plane (looked up
in the :class:`~mindvla_jax.data.synthetic.texture.GroundTexture`) or the sky; every object is an oriented
box (vehicles, pedestrians, signal heads and poles, sign plates, construction barriers) tested by the slab
method only on the pixels of its projected bounding rectangle, nearest hit wins. Faces carry patterns: tail
lights (bright while braking), the signal head's lit colour, the sign's colour and stripes by limit (its back is
plain grey, so a passed sign no longer tells the limit). The navigation cue is an arrow drawn over the FRONT
view's top left corner (white = straight, blue = left, magenta = right).

Every frame also yields a *visibility record*: pixels per object per camera, and for signs and signal heads the
pixels of their readable front face. The probes use it ("the cue is not in this frame's images").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

from mindvla_jax.data.schema import CAMERA_NAMES, CameraCalibration

CAMERA_YAW_DEG = {"FRONT": 0.0, "FRONT_LEFT": 45.0, "FRONT_RIGHT": -45.0, "SIDE_LEFT": 90.0, "SIDE_RIGHT": -90.0,
                  "REAR_LEFT": 135.0, "REAR": 180.0, "REAR_RIGHT": -135.0}
MOUNT = np.array([1.4, 0.0, 1.8])
PITCH = math.radians(8.0)
HFOV = math.radians(70.0)
FAR = 120.0

VEHICLE, PEDESTRIAN, POLE, LIGHT, SIGN, BARRIER = range(6)
LIGHT_COLOURS = np.array([[40, 255, 90], [255, 200, 0], [255, 40, 30]], np.float32)        # green, yellow, red
SIGN_COLOURS = {30: (30, 80, 235), 40: (0, 165, 140), 50: (160, 60, 220), 60: (235, 120, 20)}
NAV_COLOURS = {1: (255, 255, 255), 2: (0, 170, 255), 3: (255, 0, 220)}
SKY_TOP, SKY_HORIZON = np.array([110, 150, 215], np.float32), np.array([205, 215, 232], np.float32)
SUN = np.array([0.3, 0.5, 0.81]) / np.linalg.norm([0.3, 0.5, 0.81])


@dataclass
class Boxes:
    """Oriented boxes of one frame, world frame: centre [N, 3], yaw [N], half extents [N, 3]."""

    centre: np.ndarray
    yaw: np.ndarray
    half: np.ndarray
    colour: np.ndarray     # [N, 3] float32
    kind: np.ndarray       # [N] VEHICLE ... BARRIER
    extra: np.ndarray      # [N] braking flag / light state / speed limit
    oid: np.ndarray        # [N] object id for the visibility record


def rotation_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class CameraRig:
    """The chosen cameras at one image size; precomputes every pixel's ray and ground hit in the vehicle frame."""

    def __init__(self, cameras: list[str], image_size: tuple[int, int], supersample: int = 2):
        unknown = [c for c in cameras if c not in CAMERA_YAW_DEG]
        if unknown or not cameras:
            raise ValueError(f"cameras {cameras}: choose from {list(CAMERA_YAW_DEG)}")
        self.cameras = list(cameras)
        self.h, self.w = image_size
        if self.h < 8 or self.w < 8:
            raise ValueError(f"image size {image_size} too small (need at least 8x8)")
        self.ss = supersample
        self.focal = (self.w / 2) / math.tan(HFOV / 2)
        self.rot = [rotation_z(math.radians(CAMERA_YAW_DEG[c])) @ rotation_y(PITCH) for c in self.cameras]
        hs, ws = self.h * self.ss, self.w * self.ss
        fs = self.focal * self.ss
        u = (np.arange(ws) + 0.5)[None, :].repeat(hs, 0)
        v = (np.arange(hs) + 0.5)[:, None].repeat(ws, 1)
        cam = np.stack([np.ones_like(u), -(u - ws / 2) / fs, -(v - hs / 2) / fs], -1)
        cam /= np.linalg.norm(cam, axis=-1, keepdims=True)
        self.dirs = np.stack([cam @ r.T for r in self.rot])            # [C, hs, ws, 3], vehicle frame
        dz = self.dirs[..., 2]
        self.t_ground = np.where(dz < -1e-4, MOUNT[2] / np.maximum(-dz, 1e-4), np.inf)
        self.t_ground = np.where(self.t_ground < 400.0, self.t_ground, np.inf)
        self.ground_v = MOUNT[:2] + self.dirs[..., :2] * np.where(np.isfinite(self.t_ground), self.t_ground, 0.0)[..., None]
        elev = np.clip(self.dirs[..., 2], 0.0, 1.0)[..., None]
        self.sky = (SKY_HORIZON + (SKY_TOP - SKY_HORIZON) * np.sqrt(elev * 2.5).clip(0, 1)).astype(np.float32)
        self._nav = {k: _arrow_mask(k, self.h, self.w) for k in NAV_COLOURS}
        self._ground = np.isfinite(self.t_ground)                       # [C, hs, ws] rays that hit the ground
        # per frame only the ground texture under the rays changes: the rays' ground points and their fog
        # weights (kept, sky) are gathered once here
        fog = [np.clip((self.t_ground[ci][self._ground[ci]] - 45.0) / 120.0, 0.0, 0.55)[:, None]
               for ci in range(len(self.cameras))]
        self._ground_pts = [self.ground_v[ci][self._ground[ci]] for ci in range(len(self.cameras))]
        self._ground_keep = [1 - f for f in fog]
        self._ground_sky = [SKY_HORIZON * f for f in fog]

    def calibrations(self) -> list[CameraCalibration]:
        out = []
        for c, r in zip(self.cameras, self.rot):
            ext = np.eye(4)
            ext[:3, :3], ext[:3, 3] = r, MOUNT
            intr = np.array([self.focal, self.focal, self.w / 2, self.h / 2, 0, 0, 0, 0, 0], np.float64)
            out.append(CameraCalibration(CAMERA_NAMES[c], intr, ext, self.w, self.h))
        return out

    def render(self, texture, boxes: Boxes, pose: tuple[float, float, float], nav: int = 0):
        """Images ``[C, H, W, 3]`` uint8 for the ego rear-axle ``pose`` (x, y, yaw) and the visibility record
        ``{camera: {object id: pixels}}`` plus ``{"faces": {object id: front-face pixels}, "nav": bool}``.

        Boxes are moved into the vehicle frame once, so the precomputed vehicle-frame rays serve every frame."""
        x, y, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        vb = _in_vehicle_frame(boxes, pose)
        sun = np.array([c * SUN[0] + s * SUN[1], -s * SUN[0] + c * SUN[1], SUN[2]])
        images, visible, faces = [], {}, {}
        for ci, cam in enumerate(self.cameras):
            colour = self.sky[ci].copy()
            g = self._ground_pts[ci]
            gw = np.stack([x + c * g[:, 0] - s * g[:, 1], y + s * g[:, 0] + c * g[:, 1]], -1)
            colour[self._ground[ci]] = texture.lookup(gw).astype(np.float32) * self._ground_keep[ci] + \
                self._ground_sky[ci]
            depth = self.t_ground[ci].copy()
            owner = np.full(depth.shape, -1, np.int64)
            front = np.zeros(depth.shape, bool)
            self._boxes(self.rot[ci], MOUNT, self.dirs[ci], vb, sun, colour, depth, owner, front)
            img = self._downsample(colour)
            if nav and (cam == "FRONT" or ("FRONT" not in self.cameras and ci == 0)):
                m = self._nav[nav]
                img[m[0]] = 20.0
                img[m[1]] = NAV_COLOURS[nav]
            images.append(np.clip(img + 0.5, 0, 255).astype(np.uint8))
            vis = {}
            hit = owner >= 0
            if np.any(hit):
                counts = np.bincount(owner[hit], minlength=len(boxes.oid))
                for i in np.nonzero(counts)[0]:
                    vis[int(boxes.oid[i])] = float(counts[i]) / self.ss ** 2
                fc = np.bincount(owner[hit & front], minlength=len(boxes.oid))
                for i in np.nonzero(fc)[0]:
                    o = int(boxes.oid[i])
                    faces[o] = faces.get(o, 0.0) + float(fc[i]) / self.ss ** 2
            visible[cam] = vis
        visible["faces"] = faces
        visible["nav"] = bool(nav)
        return np.stack(images), visible

    def _downsample(self, colour: np.ndarray) -> np.ndarray:
        """The mean of each ``ss x ss`` block of the supersampled ``colour [hs, ws, 3]`` (float32).

        At 2x (the default) the four samples are added in the order ``np.mean`` adds them (row by row,
        left to right, then one division), which gives the same float32 values at a fifth of the cost."""
        blocks = colour.reshape(self.h, self.ss, self.w, self.ss, 3)
        if self.ss != 2:
            return blocks.mean((1, 3))
        return (((blocks[:, 0, :, 0] + blocks[:, 0, :, 1]) + blocks[:, 1, :, 0]) + blocks[:, 1, :, 1]) / np.float32(4)

    def solo_pixels(self, boxes: Boxes, i: int, pose: tuple[float, float, float]) -> float:
        """Pixels box ``i`` of ``boxes`` would cover in the camera that sees most of it if it were the only
        object (same rays, same resolution). Zero pixels in a frame's visibility record with a positive count
        here means another object is in front of it: occluded, not out of view or too small to see."""
        one = Boxes(*(getattr(boxes, f)[i:i + 1] for f in ("centre", "yaw", "half", "colour", "kind", "extra",
                                                            "oid")))
        vb = _in_vehicle_frame(one, pose)
        best = 0.0
        for ci in range(len(self.cameras)):
            depth = self.t_ground[ci].copy()
            owner = np.full(depth.shape, -1, np.int64)
            colour = np.zeros(depth.shape + (3,), np.float32)
            self._boxes(self.rot[ci], MOUNT, self.dirs[ci], vb, SUN, colour, depth, owner, np.zeros(depth.shape, bool))
            best = max(best, float((owner >= 0).sum()) / self.ss ** 2)
        return best

    def _boxes(self, axes, origin, dirs, boxes: Boxes, sun, colour, depth, owner, front) -> None:
        """Ray-cast ``boxes`` into the buffers (all in one frame); ``axes`` has the camera's axes as columns."""
        if not len(boxes.kind):
            return
        hs, ws = depth.shape
        fs = self.focal * self.ss
        rel = boxes.centre - origin
        dist = np.linalg.norm(rel, axis=1)
        radius = np.linalg.norm(boxes.half, axis=1)
        cam_c = rel @ axes                                               # [N, 3] in camera coordinates
        # frustum cull on bounding spheres (horizontal and vertical half angles of the view)
        ang_r = np.arcsin(np.clip(radius / np.maximum(dist, 1e-6), 0.0, 1.0))
        half_v = math.atan(hs / 2 / fs)
        in_view = (np.abs(np.arctan2(cam_c[:, 1], cam_c[:, 0])) - ang_r < HFOV / 2 + 0.02) & \
                  (np.abs(np.arctan2(cam_c[:, 2], cam_c[:, 0])) - ang_r < half_v + 0.02)
        for i in np.nonzero((dist < FAR) & ((dist < radius + 0.5) | ((cam_c[:, 0] > -radius) & in_view)))[0]:
            corners = _corners(boxes.centre[i], boxes.yaw[i], boxes.half[i]) - origin
            cc = corners @ axes
            if np.any(cc[:, 0] < 0.05):
                u0, u1, v0, v1 = 0, ws, 0, hs
            else:
                u = ws / 2 - fs * cc[:, 1] / cc[:, 0]
                v = hs / 2 - fs * cc[:, 2] / cc[:, 0]
                u0, u1 = max(0, int(math.floor(u.min()))), min(ws, int(math.ceil(u.max())) + 1)
                v0, v1 = max(0, int(math.floor(v.min()))), min(hs, int(math.ceil(v.max())) + 1)
            if u0 >= u1 or v0 >= v1:
                continue
            d = dirs[v0:v1, u0:u1]
            cy, sy = math.cos(boxes.yaw[i]), math.sin(boxes.yaw[i])
            o = origin - boxes.centre[i]
            ol = np.array([cy * o[0] + sy * o[1], -sy * o[0] + cy * o[1], o[2]])
            dl = np.stack([cy * d[..., 0] + sy * d[..., 1], -sy * d[..., 0] + cy * d[..., 1], d[..., 2]], -1)
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / np.where(np.abs(dl) < 1e-9, 1e-9, dl)
                t1 = (-boxes.half[i] - ol) * inv
                t2 = (boxes.half[i] - ol) * inv
            tmin_ax = np.minimum(t1, t2)
            tnear = tmin_ax.max(-1)
            tfar = np.maximum(t1, t2).min(-1)
            hit = (tnear <= tfar) & (tnear > 0.05) & (tnear < depth[v0:v1, u0:u1])
            if not np.any(hit):
                continue
            axis = tmin_ax.argmax(-1)
            p = ol + tnear[..., None] * dl
            normal_sign = -np.sign(np.take_along_axis(dl, axis[..., None], -1)[..., 0])
            col, is_front = _shade(boxes, i, axis, normal_sign, p, sun)
            fog = np.clip((tnear - 45.0) / 120.0, 0.0, 0.55)[..., None]
            col = col * (1 - fog) + SKY_HORIZON * fog
            sub_c = colour[v0:v1, u0:u1]
            sub_c[hit] = col[hit]
            depth[v0:v1, u0:u1][hit] = tnear[hit]
            owner[v0:v1, u0:u1][hit] = i
            front[v0:v1, u0:u1][hit] = is_front[hit]


def _in_vehicle_frame(boxes: Boxes, pose: tuple[float, float, float]) -> Boxes:
    """``boxes`` moved from the world frame into the frame of the ego at rear-axle ``pose`` (x, y, yaw)."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    rel = boxes.centre[:, :2] - np.array([x, y])
    return Boxes(np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], boxes.centre[:, 2]], -1),
                 boxes.yaw - yaw, boxes.half, boxes.colour, boxes.kind, boxes.extra, boxes.oid)


def _corners(c, yaw, half) -> np.ndarray:
    sx = np.array([1, 1, 1, 1, -1, -1, -1, -1]) * half[0]
    sy = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * half[1]
    sz = np.array([1, -1, 1, -1, 1, -1, 1, -1]) * half[2]
    cy, syaw = math.cos(yaw), math.sin(yaw)
    return np.stack([c[0] + cy * sx - syaw * sy, c[1] + syaw * sx + cy * sy, c[2] + sz], -1)


def _shade(boxes: Boxes, i: int, axis: np.ndarray, sign: np.ndarray, p: np.ndarray, sun: np.ndarray):
    """Colour of the hit points ``p`` (box-local) on face (``axis``, ``sign``) of box ``i``; and front-face mask."""
    kind = int(boxes.kind[i])
    half = boxes.half[i]
    base = boxes.colour[i]
    nl = np.zeros(p.shape)
    np.put_along_axis(nl, axis[..., None], sign[..., None], -1)
    cy, sy = math.cos(boxes.yaw[i]), math.sin(boxes.yaw[i])
    nw = np.stack([cy * nl[..., 0] - sy * nl[..., 1], sy * nl[..., 0] + cy * nl[..., 1], nl[..., 2]], -1)
    lam = (0.62 + 0.38 * np.clip(nw @ sun, 0.0, 1.0))[..., None]
    col = np.broadcast_to(base, p.shape).astype(np.float32) * lam
    front = (axis == 0) & (sign > 0)
    zr = p[..., 2] / half[2]                       # -1 (bottom) .. 1 (top)
    yr = p[..., 1] / half[1]
    if kind == VEHICLE:
        glass = (zr > 0.2) & (axis != 2)
        col = np.where(glass[..., None], col * 0.35 + 15.0, col)
        band = (np.abs(yr) > 0.55) & (zr > -0.35) & (zr < 0.1)
        rear = (axis == 0) & (sign < 0) & band
        tail = np.array([255, 30, 30] if boxes.extra[i] > 0 else [125, 20, 20], np.float32)
        col = np.where(rear[..., None], tail, col)
        col = np.where((front & band)[..., None], np.array([235, 235, 200], np.float32), col)
        front = np.zeros_like(front)
    elif kind == PEDESTRIAN:
        col = np.where((zr > 0.7)[..., None], np.array([225, 185, 155], np.float32) * lam, col)
        col = np.where((zr < -0.1)[..., None], np.array([40, 40, 90], np.float32) * lam, col)
        front = np.zeros_like(front)
    elif kind == LIGHT:
        lit = LIGHT_COLOURS[int(boxes.extra[i])]
        border = (np.abs(yr) > 0.8) | (np.abs(zr) > 0.88)
        col = np.where((front & ~border)[..., None], lit, np.where(front[..., None], 25.0, col))
    elif kind == SIGN:
        sc = np.array(SIGN_COLOURS[int(boxes.extra[i])], np.float32)
        n_stripes = int(boxes.extra[i]) // 10 - 2
        centres = np.linspace(-0.6, 0.6, n_stripes) if n_stripes > 1 else np.zeros(1)
        stripe = np.zeros(yr.shape, bool)
        for c in centres:
            stripe |= np.abs(yr - c) < 0.09
        stripe &= np.abs(zr) < 0.75
        face = np.where(stripe[..., None], np.array([250, 250, 250], np.float32), sc)
        col = np.where(front[..., None], face, col)
    elif kind == BARRIER:
        stripes = ((p[..., 1] + p[..., 2] + 10.0) % 0.8) < 0.4
        col = np.where(stripes[..., None], np.array([250, 120, 0], np.float32), np.array([245, 245, 245], np.float32))
        col = col * lam
        front = np.zeros_like(front)
    else:
        front = np.zeros_like(front)
    return col, front


def _arrow_mask(intent: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """(outline, fill) masks of the navigation arrow in the top left corner of an ``h x w`` image (clear of the
    signal heads, which hang above the road in the upper middle)."""
    size = max(6, int(round(min(h, w) * 0.3)))
    img = Image.new("L", (size, size), 0)
    d = ImageDraw.Draw(img)
    m = size / 10.0
    if intent == 1:
        pts = [(5, 0.5), (9, 4.5), (6.5, 4.5), (6.5, 9.5), (3.5, 9.5), (3.5, 4.5), (1, 4.5)]
    elif intent == 2:
        pts = [(0.5, 5), (4.5, 1), (4.5, 3.5), (9.5, 3.5), (9.5, 6.5), (4.5, 6.5), (4.5, 9)]
    else:
        pts = [(9.5, 5), (5.5, 1), (5.5, 3.5), (0.5, 3.5), (0.5, 6.5), (5.5, 6.5), (5.5, 9)]
    d.polygon([(x * m, y * m) for x, y in pts], fill=255)
    fill = np.asarray(img) > 127
    outline = np.zeros_like(fill)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            outline |= np.roll(np.roll(fill, dy, 0), dx, 1)
    full_f, full_o = np.zeros((h, w), bool), np.zeros((h, w), bool)
    r0, c0 = 1, 1
    full_f[r0:r0 + size, c0:c0 + size] = fill
    full_o[r0:r0 + size, c0:c0 + size] = outline
    return full_o, full_f
