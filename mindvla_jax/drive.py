"""The model as a closed-loop policy (``mindvla drive``): composed from above the simulator and the model.

:mod:`mindvla_jax.closedloop` (the world side) imports only the data and metrics layers; the model side is
:mod:`mindvla_jax.streaming`. This module joins them, as evaluation joins the model and the data: a
:class:`ModelPolicy` turns each planning frame the loop renders into exactly the inputs ``mindvla eval``
feeds the model -- the frame's JPEG cameras decoded and resized by the same reader
(:func:`mindvla_jax.data.wod.frame_to_sample`), the driving question tokenised by the same prompt encoder,
pose and time in the first frame's ego frame -- and runs the same deployed read-forward-write step
(:func:`mindvla_jax.evaluation.make_stream_step`: the memory channel carried from plan to plan, the cached
sampler, the answer decoded where the ordering has one, Intent-CFG). Any ordering the checkpoint can run
works (the settings are resolved and checked by :func:`mindvla_jax.evaluation.resolve_settings`); the
ego-only planner (``planner="ego_mlp"``) is the same policy without images.

The memory sees one frame per plan, so ``--replan`` sets the memory's frame spacing too: the default (the
frame spacing the model was trained with, ``frame_step_s``) keeps it in its training distribution.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mindvla_jax import evaluation
from mindvla_jax.closedloop.loop import Observation, Policy, ScenarioSpec
from mindvla_jax.config import ORDERINGS, ModelConfig
from mindvla_jax.data.pipeline import default_cameras
from mindvla_jax.data.prompt import DRIVING_QUESTION, driving_answer
from mindvla_jax.data.schema import NUM_FUTURE
from mindvla_jax.data.wod import camera_ids, frame_to_sample
from mindvla_jax.model import model as M


class ModelPolicy(Policy):
    """A trained work directory's planner in the loop: one deployed stream step per plan (module doc).

    ``settings``: :func:`evaluation.resolve_settings`' dict (ordering, intent source, guidance, Euler steps).
    The sampler's noise is ``fold_in(PRNGKey(seed), scenario index)`` split per plan, so a run is deterministic for
    a seed and every scenario's draws do not depend on which scenarios ran before it."""

    def __init__(self, params, cfg: ModelConfig, prompt_encoder, settings: dict, *, cameras=None,
                 name: str | None = None, seed: int = 0, trained_orderings=None):
        self.params, self.cfg, self.encoder, self.settings = params, cfg, prompt_encoder, settings
        self.name = name or evaluation.model_row_name(cfg, tuple(trained_orderings or (settings["ordering"],)))
        self.cameras = tuple(cameras or default_cameras(cfg.tokens.num_views))
        if len(self.cameras) != cfg.tokens.num_views:
            raise ValueError(f"drive: {len(self.cameras)} cameras {self.cameras} for a model with "
                             f"{cfg.tokens.num_views} views")
        self._camera_ids = camera_ids(self.cameras)
        self.images = cfg.planner != "ego_mlp"
        self.seed = int(seed)
        if cfg.planner == "ego_mlp":
            self.step = evaluation.make_stream_step(cfg, settings["ordering"], "none", cfg.action.cfg_scale,
                                                    cfg.action.euler_steps)
        else:
            self.step = evaluation.make_stream_step(cfg, settings["ordering"], settings["intent_source"],
                                                    settings["cfg_scale"], settings["euler_steps"])
        self.channel = None
        self.rng = None
        self.answers: list[str] = []

    def start(self, spec: ScenarioSpec) -> None:
        # placed like the parameters, so one executable serves every plan (evaluation.channel_like)
        self.channel = evaluation.channel_like(self.params, self.cfg, 1)
        self.rng = jax.random.fold_in(jax.random.PRNGKey(self.seed), spec.index)
        self.answers = []

    def inputs(self, obs: Observation) -> dict:
        """The model's frame dict (batch of one) for ``obs``: what ``mindvla eval`` would build for a frame
        with this content and no logged future."""
        tk = self.cfg.tokens
        if self.images:
            if obs.frame is None:
                raise ValueError("drive: the model reads images but the loop rendered none")
            sample = frame_to_sample(obs.frame, self._camera_ids, tk.image_size, source=obs.frame.name)
            images = sample["images"]
        else:
            images = np.zeros((tk.num_views, *tk.image_size, 3), np.uint8)
        frame = {"images": images, "past_states": np.asarray(obs.past_states, np.float32),
                 "future_xy": np.zeros((NUM_FUTURE, 2), np.float32), "has_future": np.bool_(False),
                 "future_vel": np.zeros((NUM_FUTURE, 2), np.float32), "has_future_vel": np.bool_(False),
                 "intent": np.int32(obs.intent), "intent20": np.int32(-1),
                 "pose": np.asarray(obs.pose, np.float32), "time": np.float32(obs.time), "valid": np.bool_(True)}
        if self.encoder is not None:
            frame.update(self.encoder.encode(DRIVING_QUESTION, driving_answer(obs.intent), -1))
        else:   # no tokenizer (a run on random data): an empty question, as its training data had none
            frame.update(question_ids=np.zeros(tk.question_len, np.int32),
                         question_mask=np.zeros(tk.question_len, bool),
                         answer_ids=np.zeros(tk.answer_len, np.int32), answer_mask=np.zeros(tk.answer_len, bool))
        batch = {k: jnp.asarray(np.asarray(v)[None]) for k, v in frame.items() if k in evaluation.MODEL_KEYS}
        M.check_batch(self.cfg, batch)
        return batch

    def plan(self, obs: Observation) -> np.ndarray:
        self.rng, key = jax.random.split(self.rng)
        self.channel, out = self.step(self.params, self.channel, self.inputs(obs), key)
        if "answer_ids" in out and self.encoder is not None:
            ids, mask = np.asarray(out["answer_ids"])[0], np.asarray(out["answer_mask"])[0]
            self.answers.append(self.encoder.decode(ids[mask]))
        traj = np.asarray(out["trajectory"], np.float64)[0]
        if not np.isfinite(traj).all():
            raise ValueError(f"drive: the model planned a non-finite trajectory at frame {obs.frame_index} of "
                             f"{obs.scenario.name}")
        return traj


def _data_stats(loaded) -> dict:
    """The generation settings of the work directory's data (cameras, image size, supersample, seed), from
    the split's ``stats.json``; empty if there is none (real data, random data)."""
    if not loaded.data_dir:
        return {}
    first = Path(loaded.data_dir[0] if isinstance(loaded.data_dir, (list, tuple)) else loaded.data_dir)
    for d in (first.parent, first):
        p = d / "stats.json"
        if p.is_file():
            return json.loads(p.read_text())
    return {}


def load_model_policy(workdir, *, step=None, ordering=None, intent_source=None, cfg_scale=None, euler_steps=None,
                       seed=0):
    """(ModelPolicy, render settings, info) of a work directory's checkpoint. Raises ValueError /
    FileNotFoundError with a message naming what is wrong."""
    from mindvla_jax.train import checkpoint as ckpt

    loaded = ckpt.load_for_eval(workdir, step=step)
    trained = tuple(loaded.train_cfg.orderings)
    settings = evaluation.resolve_settings(loaded.model_cfg, ordering, intent_source, cfg_scale, euler_steps, trained)
    if not settings["predicts_action"]:
        raise ValueError(f"ordering {settings['ordering']!r} plans no trajectory; closed-loop driving needs one of "
                         f"{[o for o in ORDERINGS if o != 'vqa_only']}")
    stats = _data_stats(loaded)
    tk = loaded.model_cfg.tokens
    cameras = loaded.data_cfg.cameras or None
    policy = ModelPolicy(loaded.params, loaded.model_cfg, loaded.prompt_encoder, settings, cameras=cameras,
                         seed=seed, trained_orderings=trained)
    render = {"cameras": list(policy.cameras), "image_size": list(stats.get("image_size", tk.image_size)),
              "supersample": int(stats.get("supersample", 2))}
    info = {"workdir": os.path.abspath(workdir), "step": int(loaded.step), **settings,
            "trained_orderings": list(trained), "frame_step_s": float(loaded.data_cfg.frame_step_s or 0.0),
            "data_seed": stats.get("seed", loaded.train_cfg.seed)}
    return policy, render, info
