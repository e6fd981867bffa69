"""Deployment: a batch of envs (any mix of spaces) driven by one LDM with a KV cache, one token per env step.

Usage::

    policy = Policy(model, device="cpu")
    policy.reset([(env.observation_space, env.action_space) for env in envs])   # contexts empty
    actions = policy.act(obs=[o0, o1], prev_action=[None, None], prev_reward=[0.0, 0.0],
                         prev_terminated=[False, False], prev_truncated=[False, False])
    # next step: the previous action/reward/flags of each env (also across an episode boundary: after a
    # reset pass the new episode's first obs with the last step's action, reward and terminated/truncated)
    policy.reset_env(1)   # empty env 1's context (e.g. a fresh rollout); its next token has no previous step

* ``act`` takes one entry per env, native Gymnasium values (flattened with ``ldm_core.envs.spaces``), and
  returns native actions (``unflatten_action``); an observation may also come flattened already
  (`ldm_core.evaluate.trace.FlatObs`, a replayed step). ``policy.last_logits`` holds the last call's logits
  (acting envs × the widest action among them × n_bins). ``obs[i] = None`` skips env i this call (its action is None),
  so rollouts of different lengths can share one Policy. ``first[i] = True`` (optional) also empties env i's
  context; a token is "first" (its previous action/reward/flags ignored) whenever its env's context is empty.
* Actions are deterministic: argmax of the decoder's logits under the action-space mask (categorical dims
  only their n classes; continuous dims the bins inside the Box, `tokenizer.action_class_range` — every bin
  for an unbounded dim), continuous classes decoded to the bin's value inside the Box
  (`tokenizer.decode_action`).
* Context: kept across episodes. When an env's context holds ``context`` transitions, it is slid: the last
  ``context - slide`` token embeddings (kept per env) are re-run through the backbone from position 0 to
  rebuild that env's cache, then the new token follows. RoPE positions therefore always run 0..n-1 over the
  transitions in context, exactly as in a training window, and every step's logits equal a full forward over
  the window in context (tested). The re-prefill costs one forward of ``context - slide`` tokens every
  ``slide`` steps (default slide = context // 4).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from ldm_core.data.batch import Batch
from ldm_core.envs import spaces as sp
from ldm_core.evaluate.trace import FlatObs
from ldm_core.model import tokenizer as tok
from ldm_core.model.ldm import LDM, KVCache, PrefillView, StepView, masked_argmax
from ldm_core.transition import IMAGE_SHAPE, MAX_ACT_DIMS, MAX_OBS_DIMS


class Policy:
    """Batched, KV-cached deployment of an `LDM` over envs with different observation/action spaces."""

    def __init__(self, model: LDM, device: torch.device | str = "cpu", slide: int | None = None) -> None:
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        self.context = model.cfg.context
        self.slide = max(1, self.context // 4) if slide is None else int(slide)
        if not 1 <= self.slide <= self.context:
            raise ValueError(f"slide must be in [1, {self.context}], got {self.slide}")
        self.specs: list[tuple[spaces.Space, spaces.Space]] = []
        self.last_logits: torch.Tensor | None = None

    def fork(self) -> Policy:
        """Another deployment over the same model (its own contexts and caches): a second pass can run beside
        this one, e.g. in another thread."""
        return Policy(self.model, self.device, self.slide)

    # ---------------------------------------------------------------------------------------------- state
    def reset(self, env_specs: Sequence[tuple[spaces.Space, spaces.Space]]) -> None:
        """Start over with one empty context per (observation_space, action_space)."""
        obs_l = [sp.obs_layout(o) for o, _ in env_specs]
        act_l = [sp.action_layout(a) for _, a in env_specs]
        n, dev, cfg = len(env_specs), self.device, self.model.cfg
        self.specs = list(env_specs)
        self.obs_dims = [layout.dims for layout in obs_l]
        self.act_dims = [layout.dims for layout in act_l]
        self.obs_sizes = torch.full((n, MAX_OBS_DIMS), -1, dtype=torch.long)
        self.act_sizes = torch.full((n, MAX_ACT_DIMS), -1, dtype=torch.long)
        self.act_low = torch.zeros(n, MAX_ACT_DIMS)
        self.act_high = torch.zeros(n, MAX_ACT_DIMS)
        for i, (ol, al) in enumerate(zip(obs_l, act_l)):
            self.obs_sizes[i, : ol.dims] = torch.tensor(ol.sizes, dtype=torch.long)
            self.act_sizes[i, : al.dims] = torch.tensor(al.sizes, dtype=torch.long)
            self.act_low[i, : al.dims] = torch.tensor(al.low, dtype=torch.float32)
            self.act_high[i, : al.dims] = torch.tensor(al.high, dtype=torch.float32)
        self.has_image = torch.tensor([layout.image for layout in obs_l], dtype=torch.bool)
        dtype = next(self.model.parameters()).dtype
        self.cache = KVCache(cfg, n, dev, dtype)
        self.tokens = torch.zeros(n, self.context, cfg.dim, device=dev, dtype=dtype)
        self.length = torch.zeros(n, dtype=torch.long)

    def reset_env(self, i: int) -> None:
        """Empty env `i`'s context: its next token has no previous transition."""
        self.length[i] = 0

    # ------------------------------------------------------------------------------------------------ act
    @torch.inference_mode()
    def act(
        self,
        obs: Sequence[Any],
        prev_action: Sequence[Any] | None,
        prev_reward: Sequence[float],
        prev_terminated: Sequence[bool],
        prev_truncated: Sequence[bool],
        first: Sequence[bool] | None = None,
    ) -> list[Any]:
        """One step for every env with ``obs[i] is not None``: append its transition, return its action."""
        if len(obs) != len(self.specs):
            raise ValueError(f"act got {len(obs)} observations for {len(self.specs)} envs (call reset first)")
        rows = [i for i, o in enumerate(obs) if o is not None]
        if not rows:
            return [None] * len(obs)
        for i in rows:
            if first is not None and first[i]:
                self.reset_env(i)
        batch = self._step_batch(rows, obs, prev_action, prev_reward, prev_terminated, prev_truncated)
        x = self.model.embed(batch)
        for i in rows:
            if int(self.length[i]) == self.context:
                self._slide(i)
        idx = torch.tensor(rows, device=self.device)
        pos = self.length[rows].to(self.device)
        self.tokens[idx, pos] = x[:, 0]
        hidden = self.model.backbone(x, pos=pos, cache=StepView(self.cache, pos, idx))
        self.length[rows] += 1
        width = max(self.act_dims[i] for i in rows)  # decode only the action dims some env here has
        logits = self.model.logits(hidden[:, 0], dims=torch.arange(width, device=self.device))
        self.last_logits = logits
        return self._decode(rows, logits, len(obs))

    def _slide(self, i: int) -> None:
        keep = self.context - self.slide
        self.tokens[i, :keep] = self.tokens[i, self.slide :].clone()
        self.length[i] = keep
        if keep:
            self.model.backbone(self.tokens[i : i + 1, :keep], cache=PrefillView(self.cache, i))

    def _step_batch(self, rows: list[int], obs, prev_action, prev_reward, prev_terminated, prev_truncated) -> Batch:
        n = len(rows)
        first = torch.tensor([int(self.length[i]) == 0 for i in rows])
        obs_t = torch.zeros(n, 1, MAX_OBS_DIMS)
        act_t = torch.zeros(n, 1, MAX_ACT_DIMS)
        image = torch.zeros(n, 1, *IMAGE_SHAPE, dtype=torch.uint8) if bool(self.has_image[rows].any()) else None
        reward = torch.zeros(n, 1)
        term = torch.zeros(n, 1, dtype=torch.bool)
        trunc = torch.zeros(n, 1, dtype=torch.bool)
        for j, i in enumerate(rows):
            obs_space, act_space = self.specs[i]
            o = obs[i]
            vec, img = (o.vec, o.image) if isinstance(o, FlatObs) else sp.flatten_obs(obs_space, o)
            obs_t[j, 0, : vec.shape[0]] = torch.from_numpy(vec)
            if img is not None and image is not None:
                image[j, 0] = torch.tensor(img)
            if not first[j]:
                if prev_action is None or prev_action[i] is None:
                    raise ValueError(f"env {i}: prev_action is required once its context holds a transition")
                act_t[j, 0, : self.act_dims[i]] = torch.from_numpy(sp.flatten_action(act_space, prev_action[i]))
                reward[j, 0] = float(prev_reward[i])
                term[j, 0] = bool(prev_terminated[i])
                trunc[j, 0] = bool(prev_truncated[i])
        batch = Batch(
            obs=obs_t,
            obs_sizes=self.obs_sizes[rows],
            image=image,
            has_image=self.has_image[rows],
            prev_action=act_t,
            prev_reward=reward,
            prev_terminated=term,
            prev_truncated=trunc,
            first=first[:, None],
            act_sizes=self.act_sizes[rows],
            act_low=self.act_low[rows],
            act_high=self.act_high[rows],
            target=torch.zeros(n, 1, MAX_ACT_DIMS),
            valid=torch.ones(n, 1, dtype=torch.bool),
            env_index=torch.tensor(rows),
        )
        return batch.to(self.device)

    def _decode(self, rows: list[int], logits: torch.Tensor, n_envs: int) -> list[Any]:
        width = logits.shape[1]
        sizes = self.act_sizes[rows, :width].to(self.device)
        low, high = self.act_low[rows, :width].to(self.device), self.act_high[rows, :width].to(self.device)
        cfg = self.model.cfg.tokenizer
        classes = masked_argmax(logits, sizes, tok.action_class_range(low, high, cfg))
        cont = tok.decode_action(classes, low, high, cfg)
        vec = torch.where(sizes == 0, cont, classes.float()).cpu().numpy().astype(np.float64)
        out: list[Any] = [None] * n_envs
        for j, i in enumerate(rows):
            out[i] = sp.unflatten_action(self.specs[i][1], vec[j, : self.act_dims[i]])
        return out
