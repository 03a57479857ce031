"""Baseline for `vla-rl bench rollout`: the PPO rollout a user would otherwise write in Python.

The same OpenVLA checkpoint folder (loaded by key into timm VisionTransformers + the projector +
HF transformers' LlamaForCausalLM, decode_hf.py's loader), the same tasks under gymnasium's
AsyncVectorEnv (one process per env, `spawn`, same-step auto-reset as the engine), and the
rollout loop of the Rust actor (`trainer::policy::Policy::act`), step by step:

  images -> pixel values (both towers' normalisations, batched torch ops) -> both towers ->
  projector -> prompt ids (HF tokenizer, OpenVLA's "▁" fix-up, left padding) -> patches inserted
  after BOS -> LlamaModel prefill with a DynamicCache -> 7 tokens, each drawn at the temperature
  from the softmax over the 256 action rows of lm_head only (the Rust actor's
  `restrict_to_actions`: the other 31808 rows are never multiplied), with its log-prob and the
  distribution's entropy, the 6 later ones through the KV cache -> V(s) from the value head on
  the hidden state that predicts the first token -> bin centres, un-normalised, clipped ->
  envs.step; V(final obs) of truncated episodes and V(s_T) at the end, as the trainer bootstraps.

Prints one JSON object on stdout: env-steps, wall seconds of the timed window, seconds per stage
(the keys of crates/vla-rl/src/bench_cmd.rs's STAGES) and versions.

    .venv/bin/python benches/baseline/rollout_torch.py CHECKPOINT_DIR --envs 32 --steps 40 --threads 1
"""

import argparse
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

# With the "spawn" context every env process imports this file again (as __mp_main__) to unpickle
# its env factory; the heavy imports stay under the main guard so that 32 env processes do not
# each load torch and transformers (GBs of memory, a minute of start-up on 2 cores).
if __name__ == "__main__":
    import gymnasium as gym
    import numpy as np
    import timm
    import torch
    import torch.nn as nn
    import torch.nn.functional as F
    import transformers
    from transformers import DynamicCache, PreTrainedTokenizerFast

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import decode_hf  # noqa: E402  (the checkpoint loader shared with the decode baseline)
    import vla_rl_envs  # noqa: E402
    from envs_async import make_thunk  # noqa: E402  (light module: what each env process imports)

# bf16-rounded ImageNet statistics, as OpenVLA's DINO transform applies them
# (crates/openvla/src/preprocess.rs); SigLIP's are 0.5.
DINO_MEAN = [0.484375, 0.455078125, 0.40625]
DINO_STD = [0.228515625, 0.2236328125, 0.224609375]
SPIECE_SPACE_ID = 29871
STAGES = ["env_step", "observe", "preprocess", "vision", "prompts", "assemble", "prefill", "decode",
          "sampling", "value", "unnormalize", "store", "bootstrap"]


class Timer:
    """Adds the wall time of `with timer("stage"):` blocks to `seconds[stage]` while `on`."""

    def __init__(self):
        self.seconds = {k: 0.0 for k in STAGES}
        self.on = False
        self._stage = None

    def __call__(self, stage):
        self._stage = stage
        return self

    def __enter__(self):
        self._t = time.perf_counter()

    def __exit__(self, *exc):
        if self.on:
            self.seconds[self._stage] += time.perf_counter() - self._t


class Actor:
    def __init__(self, ckpt, value_mlp_dim, temperature, dtype=None):
        self.model, cfg = decode_hf.load(ckpt)
        # bf16: the whole model (weights and activations) in bf16, logits and sampling in f32.
        dtype = dtype or torch.float32
        self.dtype = dtype
        self.model.to(dtype)
        self.lm = self.model.language_model
        self.size = cfg["image_sizes"][0]
        self.fused = cfg.get("use_fused_vision_backbone", True)
        hidden = cfg["text_config"]["hidden_size"]
        # The critic the trainer puts on the hidden state: fc1 -> GELU -> fc2 (its weights do not
        # matter for speed).
        self.value_head = (nn.Sequential(nn.Linear(hidden, value_mlp_dim), nn.GELU(), nn.Linear(value_mlp_dim, 1))
                           if value_mlp_dim > 0 else nn.Linear(hidden, 1)).eval().to(dtype)
        self.tok = PreTrainedTokenizerFast(tokenizer_file=os.path.join(ckpt, "tokenizer.json"))
        self.pad_id = cfg.get("pad_token_id", 32000)
        bins = cfg.get("n_action_bins", 256)
        self.first_action = self.pad_id - bins
        # Only the action rows of lm_head: a view, no copy.
        self.head_w = self.lm.lm_head.weight[self.first_action:self.pad_id]
        self.temperature = temperature
        stats = cfg.get("norm_stats")
        if not stats:
            with open(os.path.join(ckpt, "dataset_statistics.json")) as f:
                stats = json.load(f)
        assert len(stats) == 1, f"expected one norm_stats entry, found {list(stats)}"
        a = next(iter(stats.values()))["action"]
        self.q01, self.q99 = np.array(a["q01"]), np.array(a["q99"])
        self.mask = np.array(a.get("mask", [True] * len(a["q01"])))
        self.centers = np.linspace(-1, 1, bins)
        self.centers = (self.centers[:-1] + self.centers[1:]) / 2
        self.vocab = self.pad_id  # text vocabulary (32000); action token t decodes to bin vocab - t - 1
        dev = torch.device("cpu")
        self.norms = [(torch.tensor(DINO_MEAN, device=dev).view(1, 3, 1, 1), torch.tensor(DINO_STD).view(1, 3, 1, 1))]
        if self.fused:
            self.norms.append((torch.full((1, 3, 1, 1), 0.5), torch.full((1, 3, 1, 1), 0.5)))

    def pixel_values(self, images):
        x = torch.from_numpy(images).permute(0, 3, 1, 2)
        if x.shape[-1] != self.size:
            x = F.interpolate(x.float(), size=(self.size, self.size), mode="bicubic", antialias=True).round().clamp(0, 255)
        x = x.float() / 255.0
        return torch.cat([(x - m) / s for m, s in self.norms], 1).to(self.dtype)

    def prompts(self, instructions):
        text = [f"In: What action should the robot take to {i.lower()}?\nOut:" for i in instructions]
        ids = self.tok(text, add_special_tokens=True)["input_ids"]
        # OpenVLA's predict_action appends "▁" (29871) when the prompt does not end with it.
        ids = [r + [SPIECE_SPACE_ID] if r[-1] != SPIECE_SPACE_ID else r for r in ids]
        t = max(map(len, ids))
        input_ids = torch.tensor([[self.pad_id] * (t - len(r)) + r for r in ids])
        mask = torch.tensor([[False] * (t - len(r)) + [True] * len(r) for r in ids])
        return input_ids, mask

    def prefill(self, embeds, am):
        """Last-position hidden states [B, H] (left padding: the last position is real), the cache,
        the positions of that last token and the mask."""
        pos = (am.long().cumsum(-1) - 1).clamp(min=0)
        cache = DynamicCache()
        out = self.lm.model(inputs_embeds=embeds, attention_mask=am.long(), position_ids=pos,
                            cache=cache, use_cache=True)
        return out.last_hidden_state[:, -1], cache, pos[:, -1:], am

    def choose(self, h):
        logits = F.linear(h, self.head_w).float()
        tau = self.temperature if self.temperature > 0 else 1.0
        logp = (logits / tau).log_softmax(-1)
        ent = -(logp.exp() * logp).sum(-1)
        if self.temperature > 0:
            idx = torch.multinomial(logp.exp(), 1).squeeze(1)
        else:
            idx = logits.argmax(-1)
        return idx + self.first_action, logp.gather(1, idx[:, None]).squeeze(1), ent

    def act(self, images, instructions, timer):
        with torch.inference_mode():
            return self._act(images, instructions, timer)

    def _act(self, images, instructions, timer):
        with timer("preprocess"):
            pv = self.pixel_values(images)
        with timer("vision"):
            patches = decode_hf.patch_embeddings(self.model, pv)
        with timer("prompts"):
            ids, mask = self.prompts(instructions)
        with timer("assemble"):
            embeds, am = decode_hf.multimodal_inputs(self.model, patches, ids, mask)
        with timer("prefill"):
            h, cache, pos, am = self.prefill(embeds, am)
        first_hidden = h
        toks, lps, ents = [], [], []
        for step in range(7):
            with timer("sampling"):
                tok, lp, ent = self.choose(h)
            toks.append(tok)
            lps.append(lp)
            ents.append(ent)
            if step == 6:
                break
            with timer("decode"):
                pos = pos + 1
                am = torch.cat([am, am.new_ones(am.shape[0], 1)], 1)
                out = self.lm.model(inputs_embeds=self.lm.get_input_embeddings()(tok[:, None]),
                                    attention_mask=am.long(), position_ids=pos, cache=cache,
                                    use_cache=True)
                h = out.last_hidden_state[:, -1]
        with timer("value"):
            values = self.value_head(first_hidden).squeeze(-1).float()
        tokens = torch.stack(toks, 1)
        return tokens, torch.stack(lps, 1).sum(1), values, patches

    def values(self, images, instructions):
        """V(s) alone (prefill, no tokens drawn)."""
        with torch.inference_mode():
            return self._values(images, instructions)

    def _values(self, images, instructions):
        patches = decode_hf.patch_embeddings(self.model, self.pixel_values(images))
        ids, mask = self.prompts(instructions)
        h, _, _, _ = self.prefill(*decode_hf.multimodal_inputs(self.model, patches, ids, mask))
        return self.value_head(h).squeeze(-1).float()

    def env_actions(self, tokens):
        """Action tokens [B, 7] -> env actions in [-1, 1] (bin centres, un-normalised)."""
        idx = np.clip(self.vocab - tokens.numpy() - 1, 0, len(self.centers) - 1)
        a = self.centers[idx]
        a = np.where(self.mask, 0.5 * (a + 1) * (self.q99 - self.q01) + self.q01, a)
        return np.clip(a, -1, 1).astype(np.float32)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--tasks", default="tabletop_40")
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--steps", type=int, default=40, help="timed steps of every env, after the warm-up")
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--temperature", type=float, default=1.0)
    p.add_argument("--value-mlp-dim", type=int, default=128)
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = torch default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dtype", choices=["f32", "bf16"], default="f32",
                   help="bf16: the model's weights and activations in bf16 (logits and sampling f32)")
    p.add_argument("--greedy-tokens", nargs=2, metavar=("IMAGE", "INSTRUCTION"),
                   help="print the actor's 7 greedy tokens for one RGB image file as JSON and exit (a parity "
                        "check with `vla-rl predict --actions-only`)")
    a = p.parse_args()
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    if a.greedy_tokens:
        from PIL import Image
        path, instruction = a.greedy_tokens
        actor = Actor(a.checkpoint, a.value_mlp_dim, 0.0)
        image = np.asarray(Image.open(path).convert("RGB"))[None]
        tokens, _, _, _ = actor.act(image, [instruction], Timer())
        print(json.dumps({"tokens": tokens[0].tolist()}))
        return
    t0 = time.perf_counter()
    actor = Actor(a.checkpoint, a.value_mlp_dim, a.temperature,
                  {"f32": torch.float32, "bf16": torch.bfloat16}[a.dtype])
    suites = vla_rl_envs.suites()
    names = suites[a.tasks] if a.tasks in suites else a.tasks.split(",")
    tasks = [names[i % len(names)] for i in range(a.envs)]
    instructions = [vla_rl_envs.task_info(t)["instruction"] for t in tasks]
    # Same-step auto-reset, as the engine: a finished episode's next first observation comes back
    # at once (gymnasium's default NEXT_STEP would spend one extra step per episode on the reset).
    envs = gym.vector.AsyncVectorEnv([make_thunk(t, a.image_size) for t in tasks], context="spawn",
                                     autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    obs, _ = envs.reset(seed=a.seed)
    setup = time.perf_counter() - t0
    print(f"baseline: {a.envs} envs in {a.envs} processes ready in {setup:.1f} s", file=sys.stderr, flush=True)
    timer = Timer()
    buffer = {"tokens": [], "logp": [], "values": [], "patches": [], "rewards": []}
    episodes = 0
    for t in range(a.warmup + a.steps):
        if t == a.warmup:
            timer.on, episodes = True, 0
            buffer = {k: [] for k in buffer}
            start = time.perf_counter()
        with timer("observe"):
            images = obs["image"]
        tokens, logp, values, patches = actor.act(images, instructions, timer)
        with timer("unnormalize"):
            actions = actor.env_actions(tokens)
        with timer("store"):
            buffer["tokens"].append(tokens.numpy())
            buffer["logp"].append(logp.numpy())
            buffer["values"].append(values.numpy())
            buffer["patches"].append(patches)
        with timer("env_step"):
            obs, reward, terminated, truncated, info = envs.step(actions)
        with timer("bootstrap"):
            buffer["rewards"].append(reward)
            ended = np.logical_or(terminated, truncated)
            episodes += int(ended.sum())
            cut = np.nonzero(np.logical_and(truncated, np.logical_not(terminated)))[0]
            if len(cut):
                finals = np.stack([info["final_obs"][i]["image"] for i in cut])
                actor.values(finals, [instructions[i] for i in cut])
    with timer("bootstrap"):
        last = actor.values(obs["image"], instructions)
    wall = time.perf_counter() - start
    envs.close()
    assert len(last) == a.envs and sum(len(v) for v in buffer["logp"]) == a.envs * a.steps
    print(json.dumps({
        "env_steps": a.envs * a.steps, "wall_s": wall, "setup_s": setup, "episodes": episodes,
        "env_steps_per_s": a.envs * a.steps / wall, "stages": timer.seconds,
        "torch": torch.__version__, "transformers": transformers.__version__, "timm": timm.__version__,
        "gymnasium": gym.__version__, "threads": torch.get_num_threads(), "dtype": a.dtype,
    }))


if __name__ == "__main__":
    main()
