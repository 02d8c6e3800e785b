"""World-model training: one job, resumable, on a replay stream of (image, proprio, action) steps.

The data is one long stream with `first` flags at episode starts (DreamerV3's replay layout):
chunks are sampled anywhere, and a chunk's first step always restarts the state, as the service
does when it anchors. Checkpoints every `ckpt_every` updates make an interrupted run resumable.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from training.rssm import RSSM, RSSMConfig, gaussian_kl


@dataclass
class Stream:
    """Replay stream: every array has the same leading axis M (steps of all episodes)."""

    image: np.ndarray  # uint8 [M, H, W, C]
    proprio: np.ndarray  # float32 [M, P]
    action: np.ndarray  # float32 [M, A]: the action taken at this step (0 at terminal steps)
    privileged: np.ndarray  # float32 [M, K]: training-time targets (never exported)
    failure: np.ndarray  # bool [M]
    first: np.ndarray  # bool [M]

    def __len__(self) -> int:
        return len(self.first)


@dataclass(frozen=True)
class WMTrainConfig:
    steps: int = 3000
    batch: int = 16
    chunk: int = 32
    lr: float = 6e-4
    grad_clip: float = 100.0
    kl_dyn: float = 0.5
    kl_rep: float = 0.1
    free_nats: float = 1.0
    privileged_weight: float = 20.0
    proprio_weight: float = 1.0
    margin_weight: float = 1.0
    decoder_weight: float = 1.0
    decoder_frames: int = 64
    hinge: float = 0.75
    seed: int = 0
    bf16: bool | None = None
    """bfloat16 autocast of the CNN and decoder; None: where the hardware computes it natively
    (`bf16_native`). On a CPU without AMX or AVX512-BF16 it is emulated and an update took
    about twelve times as long as in float32."""
    ckpt_every: int = 250
    log_every: int = 25


def bf16_native(device: str) -> bool:
    """Whether bfloat16 is fast here: a CUDA device, or a CPU with AMX or AVX512-BF16."""
    if device.startswith("cuda"):
        return True
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(f in flags.split() for f in ("amx_bf16", "avx512_bf16"))


def sample_chunks(stream: Stream, batch: int, chunk: int, rng: np.random.Generator,
                  device: str = "cpu") -> dict:
    starts = rng.integers(0, len(stream) - chunk, size=batch)
    idx = starts[:, None] + np.arange(chunk)[None]
    first = stream.first[idx].copy()
    first[:, 0] = True
    out = {
        "image": torch.from_numpy(stream.image[idx]),
        "proprio": torch.from_numpy(stream.proprio[idx]),
        "action": torch.from_numpy(stream.action[idx]),
        "privileged": torch.from_numpy(stream.privileged[idx]),
        "failure": torch.from_numpy(stream.failure[idx]),
        "first": torch.from_numpy(first),
    }
    return out if device == "cpu" else {k: v.to(device) for k, v in out.items()}


def world_model_loss(model: RSSM, b: dict, cfg: WMTrainConfig) -> tuple[Tensor, dict[str, float]]:
    o = model.observe(b["image"], b["proprio"], b["action"], b["first"])
    scored = (~b["first"]).float()  # priors exist only after a step
    n_scored = scored.sum().clamp(min=1.0)

    kl_dyn = gaussian_kl(o["post_mean"].detach(), o["post_std"].detach(), o["prior_mean"],
                         o["prior_std"])
    kl_rep = gaussian_kl(o["post_mean"], o["post_std"], o["prior_mean"].detach(),
                         o["prior_std"].detach())
    kl = (cfg.kl_dyn * kl_dyn.clamp(min=cfg.free_nats)
          + cfg.kl_rep * kl_rep.clamp(min=cfg.free_nats))
    kl = (kl * scored).sum() / n_scored

    head = model.privileged_head
    priv = b["privileged"]
    priv_post = ((head(o["post_mean"]) - priv) ** 2).sum(-1).mean()
    priv_prior = ((((head(o["prior_mean"]) - priv) ** 2).sum(-1)) * scored).sum() / n_scored

    feat = torch.cat([o["h"], o["post_mean"]], dim=-1)
    proprio = ((model.proprio_head(feat) - b["proprio"]) ** 2).sum(-1).mean()
    lm = model.margin_head(feat).squeeze(-1)
    fail = b["failure"].float()
    margin = (fail * torch.relu(cfg.hinge + lm) + (1 - fail) * torch.relu(cfg.hinge - lm)).mean()

    flat = feat.detach().flatten(0, 1)
    pick = torch.randperm(flat.shape[0])[: cfg.decoder_frames].to(flat.device)
    target = b["image"].flatten(0, 1)[pick].float() / 255.0
    with torch.autocast(flat.device.type, dtype=torch.bfloat16, enabled=bool(cfg.bf16)):
        pixels = model.decoder(flat[pick])
    recon = ((pixels.float() - target) ** 2).sum((1, 2, 3)).mean()

    loss = (kl + cfg.privileged_weight * (priv_post + priv_prior) + cfg.proprio_weight * proprio
            + cfg.margin_weight * margin + cfg.decoder_weight * recon / 100.0)
    parts = {"loss": loss, "kl_dyn": (kl_dyn * scored).sum() / n_scored,
             "kl_rep": (kl_rep * scored).sum() / n_scored, "priv_post": priv_post,
             "priv_prior": priv_prior, "proprio": proprio, "margin": margin, "recon": recon}
    logs = {k: float(v.detach()) for k, v in parts.items()}
    return loss, logs


def train_world_model(
    stream: Stream,
    model_cfg: RSSMConfig,
    cfg: WMTrainConfig,
    out_dir: Path,
    progress: bool = True,
    device: str = "cpu",
) -> RSSM:
    """Train (or resume) a world model on `device`; checkpoints (CPU tensors) and a JSONL log go
    to out_dir; the model comes back on the CPU, where the later stages and the export run."""
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = RSSM(model_cfg)
    if cfg.bf16 is None:
        cfg = replace(cfg, bf16=bf16_native(device))
    model.encoder.bf16 = bool(cfg.bf16)  # the CNN branch only; positions and MLPs stay float32
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, eps=1e-6)
    ckpt = out_dir / "world_model.pt"
    step = 0
    if ckpt.is_file():
        state = torch.load(ckpt, weights_only=False, map_location=device)
        _check_target(ckpt, state, cfg)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        step = state["step"]
        rng = np.random.default_rng([cfg.seed, step])
    log = (out_dir / "world_model.jsonl").open("a")
    bar = tqdm(total=cfg.steps, initial=step, desc="world model", disable=not progress)
    t0 = time.time()
    while step < cfg.steps:
        batch = sample_chunks(stream, cfg.batch, cfg.chunk, rng, device)
        for group in opt.param_groups:  # cosine decay to 10%: late updates refine precision
            group["lr"] = cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / cfg.steps)))
        loss, logs = world_model_loss(model, batch, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        step += 1
        bar.update(1)
        if not math.isfinite(logs["loss"]):
            raise FloatingPointError(f"world-model loss is {logs['loss']} at step {step}")
        if step % cfg.log_every == 0 or step == cfg.steps:
            logs.update(step=step, seconds=round(time.time() - t0, 1))
            log.write(json.dumps(logs) + "\n")
            log.flush()
            bar.set_postfix(priv=f"{logs['priv_post']:.4f}", kl=f"{logs['kl_dyn']:.2f}",
                            m=f"{logs['margin']:.3f}")
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            tmp = ckpt.with_suffix(".tmp")
            torch.save({"model": _cpu(model.state_dict()), "opt": _cpu(opt.state_dict()),
                        "step": step,
                        "model_cfg": asdict(model_cfg), "train_cfg": asdict(cfg)}, tmp)
            tmp.replace(ckpt)
    bar.close()
    log.close()
    model.encoder.bf16 = False
    model.to("cpu")
    model.eval()
    return model


def _cpu(state: Any) -> Any:
    """A state dict with every tensor on the CPU (checkpoints load anywhere)."""
    if isinstance(state, Tensor):
        return state.cpu()
    if isinstance(state, dict):
        return {k: _cpu(v) for k, v in state.items()}
    if isinstance(state, list | tuple):
        return type(state)(_cpu(v) for v in state)
    return state


class CheckpointMismatchError(ValueError):
    """A work folder's world model belongs to another run's configuration."""


def _check_target(ckpt: Path, state: dict, cfg: WMTrainConfig) -> None:
    """Refuse a checkpoint trained toward another number of updates: its learning-rate schedule
    (cosine over `steps`) and every later stage's checkpoint in the folder belong to that run."""
    planned = state.get("train_cfg", {}).get("steps", cfg.steps)
    if planned != cfg.steps:
        raise CheckpointMismatchError(
            f"{ckpt} is a world model trained toward {planned} updates (now at {state['step']}); "
            f"this run asks for {cfg.steps}. Its schedule and the stages after it belong to that "
            "run: give this one its own work folder (--work).")


def finished_world_model(ckpt: Path, cfg: WMTrainConfig) -> RSSM | None:
    """The checkpoint's model if it completed `cfg.steps` updates, None if there is none yet or it
    is part-way (train_world_model resumes it); a different target is refused."""
    if not ckpt.is_file():
        return None
    state = torch.load(ckpt, weights_only=False, map_location="cpu")
    _check_target(ckpt, state, cfg)
    return _model_of(state) if state["step"] >= cfg.steps else None


def load_world_model(path: Path) -> RSSM:
    return _model_of(torch.load(path, weights_only=False, map_location="cpu"))


def _model_of(state: dict) -> RSSM:
    model = RSSM(RSSMConfig(**state["model_cfg"]))
    model.load_state_dict(state["model"])
    model.eval()
    return model
