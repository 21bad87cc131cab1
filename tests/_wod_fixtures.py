"""Test frames cut from a known, analytic drive, and a raw-wire-format re-encoder for repeated scalars."""

from __future__ import annotations

import io

import numpy as np
from google.protobuf.descriptor import FieldDescriptor as FD
from PIL import Image

from mindvla_jax.data.schema import CameraCalibration, DrivingFrame


def tiny_jpeg(seed: int, size=(16, 16)) -> bytes:
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, 3)
    img = np.broadcast_to(base, (*size, 3)).astype(np.uint8).copy()
    img[: size[0] // 2] //= 2  # some structure so resizing is not trivial
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


# The drive: world position p(t), heading = direction of motion, slow enough that float32 storage keeps ~1e-7 m.
def drive_xy(t):
    t = np.asarray(t, np.float64)
    return np.stack([1.5 * t + 0.4 * np.sin(0.7 * t), 0.6 * (1 - np.cos(0.5 * t)) + 0.1 * t], -1)


def drive_vel(t):
    t = np.asarray(t, np.float64)
    return np.stack([1.5 + 0.28 * np.cos(0.7 * t), 0.3 * np.sin(0.5 * t) + 0.1], -1)


def drive_acc(t):
    t = np.asarray(t, np.float64)
    return np.stack([-0.196 * np.sin(0.7 * t), 0.15 * np.cos(0.5 * t)], -1)


def drive_pose(t):
    """World (x, y, yaw) of the ego at time t."""
    v = drive_vel(t)
    return np.concatenate([drive_xy(t), np.arctan2(v[..., 1], v[..., 0])[..., None]], -1)


class StopDrive:
    """The analytic drive, ``speed`` times faster, with a standstill of ``stop_s`` seconds starting at
    ``stop_at`` (a cosine speed ramp of ``ramp_s`` seconds down before it and up after it). Time is warped,
    u(t) = integral of the speed factor g(t), so the path is the same curve and the heading is constant while
    the car stands (it does not turn in place)."""

    def __init__(self, stop_at: float, stop_s: float, ramp_s: float = 2.0, speed: float = 3.0):
        self.a, self.b, self.r, self.c = stop_at, stop_at + stop_s, ramp_s, speed

    def _g(self, t):
        """(u, u', u'') at t."""
        t = np.asarray(t, np.float64)
        a, b, r = self.a, self.b, self.r
        u0 = a - r  # u at the start of the ramp down
        down = np.clip(t - u0, 0, r)
        u = np.minimum(t, u0) + (0.5 * down + 0.5 * r / np.pi * np.sin(np.pi * down / r))
        up = np.clip(t - b, 0, r)
        u = u + (0.5 * up - 0.5 * r / np.pi * np.sin(np.pi * up / r)) + np.maximum(t - b - r, 0)
        g = np.where(t < u0, 1.0, np.where(t < a, 0.5 * (1 + np.cos(np.pi * down / r)), np.where(
            t < b, 0.0, np.where(t < b + r, 0.5 * (1 - np.cos(np.pi * up / r)), 1.0))))
        dg = np.where((t >= u0) & (t < a), -0.5 * np.pi / r * np.sin(np.pi * down / r), np.where(
            (t >= b) & (t < b + r), 0.5 * np.pi / r * np.sin(np.pi * up / r), 0.0))
        return u, g, dg

    def xy(self, t):
        u, _, _ = self._g(t)
        return drive_xy(self.c * u)

    def vel(self, t):
        u, g, _ = self._g(t)
        return drive_vel(self.c * u) * (self.c * g)[..., None]

    def acc(self, t):
        u, g, dg = self._g(t)
        return drive_acc(self.c * u) * ((self.c * g) ** 2)[..., None] + drive_vel(self.c * u) * (self.c * dg)[..., None]

    def pose(self, t):
        u, _, _ = self._g(t)
        v = drive_vel(self.c * u)
        return np.concatenate([drive_xy(self.c * u), np.arctan2(v[..., 1], v[..., 0])[..., None]], -1)


class _Default:
    xy, vel, acc, pose = staticmethod(drive_xy), staticmethod(drive_vel), staticmethod(drive_acc), \
        staticmethod(drive_pose)


def _to_local(pose, vec, translate: bool):
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = vec - pose[:2] if translate else vec
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def make_frame(seq: str, index: int, t: float, *, with_future=True, with_pose=False, cameras=(1, 2, 3),
               raters=((7.5,), (3.0,), (-1.0,)), t0: float = 100.0, with_future_vel=False, drive=None,
               noise: float = 0.0, placeholders: bool = False) -> DrivingFrame:
    """Frame `index` of sequence `seq` at drive time t (seconds); states exact in float64. ``with_future_vel``
    also logs the future velocities (which the official release leaves out). ``drive``: an object with
    xy/vel/acc/pose(t) (default: the analytic drive); ``noise``: std (m) of Gaussian noise on every logged
    position; ``placeholders``: the frame is unrated the way the release writes it (three score-only -1
    entries, no positions)."""
    d = drive or _Default
    pose = d.pose(t)
    past_t = t + np.arange(-15, 1) * 0.25
    fut_t = t + np.arange(1, 21) * 0.25
    rng = np.random.default_rng([index, int(1e3 * t) % (1 << 31)])
    past = np.concatenate([_to_local(pose, d.xy(past_t), True), _to_local(pose, d.vel(past_t), False),
                           _to_local(pose, d.acc(past_t), False)], -1)
    past[:, :2] += noise * rng.normal(size=(16, 2))
    future = _to_local(pose, d.xy(fut_t), True) + noise * rng.normal(size=(20, 2)) if with_future else None
    future_vel = _to_local(pose, d.vel(fut_t), False) if with_future and with_future_vel else None
    prefs = []
    for r, (score,) in enumerate(raters):
        if placeholders:
            prefs.append((None, -1.0))
        elif future is not None:
            prefs.append((future + np.array([0.0, 0.3 * (r - 1)]), score))
    cals = [CameraCalibration(name=c, intrinsic=np.array([20.0 + c, 21.0, 8.0, 8.5, 0.01, -0.02, 0.0, 0.001, 0.0]),
                              extrinsic=np.eye(4) + 0.01 * c, width=16, height=16) for c in cameras]
    world = None
    if with_pose:
        world = np.eye(4)
        world[:2, :2] = [[np.cos(pose[2]), -np.sin(pose[2])], [np.sin(pose[2]), np.cos(pose[2])]]
        world[:2, 3] = pose[:2]
        world[2, 3] = 0.5
    return DrivingFrame(name=f"{seq}-{index:03d}", timestamp_micros=int(round((t0 + t) * 1e6)),
                        images={c: tiny_jpeg(1000 * index + c) for c in cameras}, calibrations=cals,
                        past_states=past, future_states=future, intent=1 + index % 3,
                        preference_trajectories=prefs, pose=world, future_vel=future_vel)


def make_sequence(seq: str, n: int, dt: float, start: float = 0.0, **kw) -> list[DrivingFrame]:
    return [make_frame(seq, i, start + i * dt, **kw) for i in range(n)]


def assert_frames_equal(a: DrivingFrame, b: DrivingFrame, atol=0.0):
    assert a.name == b.name and a.timestamp_micros == b.timestamp_micros and a.intent == b.intent
    assert a.images == b.images
    assert len(a.calibrations) == len(b.calibrations)
    for ca, cb in zip(a.calibrations, b.calibrations):
        assert (ca.name, ca.width, ca.height) == (cb.name, cb.width, cb.height)
        np.testing.assert_array_equal(ca.intrinsic, cb.intrinsic)
        np.testing.assert_array_equal(ca.extrinsic, cb.extrinsic)
    np.testing.assert_allclose(a.past_states, b.past_states, atol=atol, rtol=0)
    assert (a.future_states is None) == (b.future_states is None)
    if a.future_states is not None:
        np.testing.assert_allclose(a.future_states, b.future_states, atol=atol, rtol=0)
    assert len(a.preference_trajectories) == len(b.preference_trajectories)
    for (xa, sa), (xb, sb) in zip(a.preference_trajectories, b.preference_trajectories):
        np.testing.assert_allclose(xa, xb, atol=atol, rtol=0)
        assert sa == sb
    assert (a.pose is None) == (b.pose is None)
    if a.pose is not None:
        np.testing.assert_array_equal(a.pose, b.pose)
    assert (a.future_vel is None) == (b.future_vel is None)
    if a.future_vel is not None:
        np.testing.assert_allclose(a.future_vel, b.future_vel, atol=atol, rtol=0)


def float32_frame(f: DrivingFrame) -> DrivingFrame:
    """The frame as the proto stores it (states are float32)."""
    import dataclasses
    return dataclasses.replace(
        f, past_states=f.past_states.astype(np.float32),
        future_states=None if f.future_states is None else f.future_states.astype(np.float32),
        future_vel=None if f.future_vel is None else f.future_vel.astype(np.float32),
        preference_trajectories=[(x.astype(np.float32), float(np.float32(s))) for x, s in f.preference_trajectories])


# ------------------------------------------------------------------------------------- raw wire-format rewriting

_FIXED = {FD.TYPE_FLOAT: 4, FD.TYPE_FIXED32: 4, FD.TYPE_SFIXED32: 4,
          FD.TYPE_DOUBLE: 8, FD.TYPE_FIXED64: 8, FD.TYPE_SFIXED64: 8}
_SCALAR_NOT_LEN = set(_FIXED) | {FD.TYPE_INT32, FD.TYPE_INT64, FD.TYPE_UINT32, FD.TYPE_UINT64, FD.TYPE_SINT32,
                                 FD.TYPE_SINT64, FD.TYPE_BOOL, FD.TYPE_ENUM}


def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return result, i


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def repack(data: bytes, desc, packed: bool) -> bytes:
    """Re-encode every repeated numeric field of a serialized message (recursively) packed or unpacked."""
    entries, elements = [], {}
    i = 0
    while i < len(data):
        key, i = _read_varint(data, i)
        num, wt = key >> 3, key & 7
        start = i
        if wt == 0:
            _, i = _read_varint(data, i)
            raw = data[start:i]
        elif wt == 1:
            i += 8
            raw = data[start:i]
        elif wt == 5:
            i += 4
            raw = data[start:i]
        elif wt == 2:
            n, i = _read_varint(data, i)
            raw = data[i:i + n]
            i += n
        else:
            raise ValueError(f"unsupported wire type {wt}")
        field = desc.fields_by_number.get(num)
        if field is not None and field.is_repeated and field.type in _SCALAR_NOT_LEN:
            lst = elements.setdefault(num, (field, []))[1]
            if wt == 2:  # packed run: split into elements
                j = 0
                while j < len(raw):
                    if field.type in _FIXED:
                        lst.append(raw[j:j + _FIXED[field.type]])
                        j += _FIXED[field.type]
                    else:
                        k = j
                        _, j = _read_varint(raw, j)
                        lst.append(raw[k:j])
            else:
                lst.append(raw)
            continue
        if field is not None and field.type == FD.TYPE_MESSAGE and wt == 2:
            raw = repack(raw, field.message_type, packed)
        entries.append((num, wt, raw))
    out = bytearray()
    for num, wt, raw in entries:
        out += _varint(num << 3 | wt)
        out += _varint(len(raw)) + raw if wt == 2 else raw
    for num, (field, lst) in elements.items():
        if packed:
            body = b"".join(lst)
            out += _varint(num << 3 | 2) + _varint(len(body)) + body
        else:
            ewt = 0 if field.type not in _FIXED else (5 if _FIXED[field.type] == 4 else 1)
            for raw in lst:
                out += _varint(num << 3 | ewt) + raw
    return bytes(out)


def wire_types(data: bytes, desc, path=()) -> set[tuple[str, int]]:
    """{(dotted field path, wire type)} of every field occurrence of a serialized message, recursively."""
    found = set()
    i = 0
    while i < len(data):
        key, i = _read_varint(data, i)
        num, wt = key >> 3, key & 7
        field = desc.fields_by_number.get(num)
        name = ".".join(path + (field.name if field else str(num),))
        found.add((name, wt))
        if wt == 0:
            _, i = _read_varint(data, i)
        elif wt == 1:
            i += 8
        elif wt == 5:
            i += 4
        else:
            n, i = _read_varint(data, i)
            if field is not None and field.type == FD.TYPE_MESSAGE:
                found |= wire_types(data[i:i + n], field.message_type, path + (field.name,))
            i += n
    return found


# ------------------------------------------------------------------------------------------------ tiny tokenizer

WORDS = ("what should the ego vehicle do next ? turn left right go straight at intersection slow down stop "
         "is there a pedestrian yes no light red green").split()


def tiny_tokenizer(tmp_dir):
    """A WordLevel tokenizer over WORDS + the project's special tokens, saved and reloaded via AutoTokenizer."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import AutoTokenizer, PreTrainedTokenizerFast

    from mindvla_jax.data.prompt import SPECIAL_TOKENS

    vocab = {t: i for i, t in enumerate(list(SPECIAL_TOKENS) + ["<|unk|>"] + list(WORDS))}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<|unk|>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.decoder = decoders.WordPiece(prefix="##")
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="<|unk|>", pad_token="<|pad|>",
                                   eos_token="<|eos|>",
                                   additional_special_tokens=[t for t in SPECIAL_TOKENS if t not in
                                                              ("<|pad|>", "<|eos|>")])
    fast.save_pretrained(str(tmp_dir))
    return AutoTokenizer.from_pretrained(str(tmp_dir))
