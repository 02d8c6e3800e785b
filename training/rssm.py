"""A compact DreamerV3-style RSSM for image-plus-proprioception robots, written to export cleanly.

Why our own rather than torchrl's DreamerV3 modules: every network here must export to ONNX with
the bundle's exact signatures (encoder, dynamics-with-prior, posterior, decoder as separate graphs
with a batch axis), the GRU must be traceable by the legacy exporter (so it is written out from
Linear and LayerNorm, DreamerV3's own normalised GRU), and training must be cheap on two CPU
cores. The whole model is ~300 lines, which is less than the glue torchrl's modules would need.

Choices that make the one-step prediction error e_t discriminative (FACTS.md: a plain RSSM on a
CPU budget does not even draw the car, and e_t then ignores the car):
- The encoder has a branch of colour-detector centroids at full resolution, in float32 (after
  Levine et al.'s spatial soft-argmax, with relu weights so edge pixels count by coverage):
  moving objects become sub-pixel coordinates instead of a few pixels lost in a pixel loss.
  A spatial soft-argmax on CNN features reached 0.07 units of position error after 2000
  updates here; the centroid branch reaches about 0.01 within a few hundred.
- Gaussian stochastic units whose mean is tied to privileged state by a *linear* auxiliary head at
  training time (posterior and prior alike), so distances in s are distances in the world.
- The posterior sees the observation only (h is an input of the contract but unused): the scene is
  fully observed, and a posterior that leans on the prior would follow a wrong model under a shift
  and hide the error we want to measure.
- The image decoder trains on stop-gradient features: it exists for pictures of the nominal and
  worst-case imagination, and its pixel loss (whose plateau swamps small objects) does not shape
  the latent.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass(frozen=True)
class RSSMConfig:
    image_size: int = 64
    image_channels: int = 3
    proprio_size: int = 2
    action_size: int = 1
    privileged_size: int = 4
    deter: int = 128
    stoch: int = 32
    hidden: int = 256
    embed: int = 128
    cnn_depth: int = 32
    cnn_pool: int = 1
    """The CNN branch sees the image average-pooled by this factor (the centroids keep the full
    resolution): a 2 makes its convolutions a quarter of the work (`training.distill`)."""
    keypoints: int = 8
    min_std: float = 0.05
    decoder_depth: int = 32


class SpatialCentroid(nn.Module):
    """Centroids of learned colour detectors at full resolution: sub-pixel object positions.

    w_k = relu(1x1 conv of the pixels); returns sum(w_k x) / sum(w_k), the same for y, and
    log sum(w_k) (is the object in view). With anti-aliased images a detector that is zero on the
    background weighs edge pixels by coverage, so the centroid moves continuously with the
    object. Computed in float32 even under autocast: bf16's 8-bit mantissa would round
    positions to about a pixel.
    """

    def __init__(self, channels: int, detectors: int, height: int, width: int) -> None:
        super().__init__()
        self.detect = nn.Conv2d(channels, detectors, 1)
        ys, xs = torch.meshgrid(
            torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij"
        )
        self.register_buffer("xs", xs.reshape(-1))
        self.register_buffer("ys", ys.reshape(-1))

    def forward(self, x: Tensor) -> Tensor:
        with torch.autocast(x.device.type, enabled=False):
            w = F.relu(self.detect(x.float())).flatten(2)  # [B, K, HW]
            mass = w.sum(-1) + 1e-3
            return torch.cat([(w @ self.xs) / mass, (w @ self.ys) / mass, torch.log(mass)], -1)


class Encoder(nn.Module):
    """image uint8 [B, H, W, C] + proprio [B, P] -> embed [B, E].

    Two branches: colour-detector centroids at full resolution (where things are, precisely)
    and a small strided CNN (what the scene looks like). Only the CNN runs under bf16 autocast.
    """

    def __init__(self, cfg: RSSMConfig) -> None:
        super().__init__()
        d, k, s, pool = cfg.cnn_depth, cfg.keypoints, cfg.image_size, cfg.cnn_pool
        if pool < 1 or s % (8 * pool):
            raise ValueError(f"cnn_pool {pool} must be >= 1 and divide image_size / 8 ({s})")
        self.centroids = SpatialCentroid(cfg.image_channels, k, s, s)
        self.pool = pool
        self.conv1 = nn.Conv2d(cfg.image_channels, d, 4, stride=2, padding=1)  # s/2
        self.conv2 = nn.Conv2d(d, 2 * d, 4, stride=2, padding=1)  # s/4
        self.conv3 = nn.Conv2d(2 * d, 2 * d, 4, stride=2, padding=1)  # s/8
        self.glob = nn.Linear(2 * d * (s // (8 * pool)) ** 2, 64)
        self.out = nn.Sequential(
            nn.Linear(3 * k + 64 + cfg.proprio_size, cfg.embed), nn.LayerNorm(cfg.embed), nn.SiLU()
        )
        self.bf16 = False

    def forward(self, image: Tensor, proprio: Tensor) -> Tensor:
        x = image.to(torch.float32).permute(0, 3, 1, 2) / 255.0 - 0.5
        kp = self.centroids(x)
        if self.pool > 1:
            x = F.avg_pool2d(x, self.pool)
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            g = F.silu(self.conv3(F.silu(self.conv2(F.silu(self.conv1(x))))))
            g = F.silu(self.glob(g.flatten(1)))
        return self.out(torch.cat([kp, g.float(), proprio], dim=-1))


class NormGRU(nn.Module):
    """DreamerV3's GRU: one Linear on [x, h], LayerNorm, update gate biased to keep h (-1)."""

    def __init__(self, inp: int, size: int) -> None:
        super().__init__()
        self.linear = nn.Linear(inp + size, 3 * size, bias=False)
        self.norm = nn.LayerNorm(3 * size)
        self.size = size

    def forward(self, x: Tensor, h: Tensor) -> Tensor:
        parts = self.norm(self.linear(torch.cat([x, h], dim=-1)))
        reset, cand, update = torch.split(parts, self.size, dim=-1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1.0)
        return update * cand + (1 - update) * h


def mlp(inp: int, hidden: int, out: int, layers: int = 2) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = inp
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.LayerNorm(hidden), nn.SiLU()]
        d = hidden
    mods.append(nn.Linear(d, out))
    return nn.Sequential(*mods)


class Decoder(nn.Module):
    """feat -> image in [0, 1], [B, H, W, C] (for pictures; trained on detached features)."""

    def __init__(self, cfg: RSSMConfig) -> None:
        super().__init__()
        d = cfg.decoder_depth
        self.base = cfg.image_size // 16
        self.d = d
        self.fc = nn.Linear(cfg.deter + cfg.stoch, 4 * d * self.base**2)
        self.up = nn.Sequential(
            nn.ConvTranspose2d(4 * d, 4 * d, 4, 2, 1), nn.SiLU(),
            nn.ConvTranspose2d(4 * d, 2 * d, 4, 2, 1), nn.SiLU(),
            nn.ConvTranspose2d(2 * d, d, 4, 2, 1), nn.SiLU(),
            nn.ConvTranspose2d(d, cfg.image_channels, 4, 2, 1),
        )

    def forward(self, feat: Tensor) -> Tensor:
        x = self.fc(feat).reshape(-1, 4 * self.d, self.base, self.base)
        return torch.sigmoid(self.up(x)).permute(0, 2, 3, 1)


class RSSM(nn.Module):
    def __init__(self, cfg: RSSMConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.img_in = nn.Sequential(
            nn.Linear(cfg.stoch + cfg.action_size, cfg.hidden), nn.LayerNorm(cfg.hidden), nn.SiLU()
        )
        self.gru = NormGRU(cfg.hidden, cfg.deter)
        self.prior_net = mlp(cfg.deter, cfg.hidden, 2 * cfg.stoch)
        self.post_net = mlp(cfg.embed, cfg.hidden, 2 * cfg.stoch)
        self.decoder = Decoder(cfg)
        self.proprio_head = mlp(cfg.deter + cfg.stoch, cfg.hidden, cfg.proprio_size, 1)
        self.margin_head = mlp(cfg.deter + cfg.stoch, cfg.hidden, 1)
        self.privileged_head = nn.Linear(cfg.stoch, cfg.privileged_size)

    def initial(self, batch: int, like: Tensor) -> tuple[Tensor, Tensor]:
        z = like.new_zeros(batch, self.cfg.deter)
        return z, like.new_zeros(batch, self.cfg.stoch)

    def _dist(self, stats: Tensor) -> tuple[Tensor, Tensor]:
        mean, raw = torch.chunk(stats, 2, dim=-1)
        return mean, F.softplus(raw) + self.cfg.min_std

    def step(self, h: Tensor, s: Tensor, a: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """h' = GRU(h, s, a); prior mean and std of s' given h'."""
        h2 = self.gru(self.img_in(torch.cat([s, a], dim=-1)), h)
        mean, std = self._dist(self.prior_net(h2))
        return h2, mean, std

    def posterior(self, h: Tensor, embed: Tensor) -> tuple[Tensor, Tensor]:
        del h  # see the module docstring: the posterior is Markov in the observation
        return self._dist(self.post_net(embed))

    def observe(
        self, image: Tensor, proprio: Tensor, action: Tensor, first: Tensor
    ) -> dict[str, Tensor]:
        """Filter a batch of sequences [B, T, ...]; action[:, t] is the action taken at t.

        Returns per-step h, posterior (mean, std, sample), prior (mean, std) of s_t given h_t.
        Where `first` (t = 0 of a chunk is always first), h = 0 and the prior is meaningless:
        the loss masks it.
        """
        B, T = action.shape[:2]
        embed = self.encoder(image.flatten(0, 1), proprio.flatten(0, 1)).unflatten(0, (B, T))
        h, s = self.initial(B, embed)
        a_prev = torch.zeros_like(action[:, 0])
        out: dict[str, list[Tensor]] = {k: [] for k in
                                        ("h", "post_mean", "post_std", "s", "prior_mean",
                                         "prior_std")}
        for t in range(T):
            # h_0 = 0 exactly at an episode's (or a chunk's) first step, as the service anchors
            keep = (~first[:, t]).to(embed.dtype).unsqueeze(-1)
            h2, pm, ps = self.step(h, s, a_prev)
            h = h2 * keep
            qm, qs = self.posterior(h, embed[:, t])
            s = qm + qs * torch.randn_like(qs)
            for k, v in zip(out, (h, qm, qs, s, pm, ps), strict=True):
                out[k].append(v)
            a_prev = action[:, t]
        return {k: torch.stack(v, dim=1) for k, v in out.items()}


def gaussian_kl(m1: Tensor, s1: Tensor, m2: Tensor, s2: Tensor) -> Tensor:
    """KL(N(m1, s1) || N(m2, s2)) summed over the last axis."""
    return (torch.log(s2 / s1) + (s1**2 + (m1 - m2) ** 2) / (2 * s2**2) - 0.5).sum(-1)


# ---------------------------------------------------------------------------------------------
# The bundle's roles as modules over one RSSM (what training/*.py export; one graph each)


class DynamicsRole(nn.Module):
    """(h, s, action) -> (h_next, prior mean): the `dynamics` role."""

    def __init__(self, m: RSSM) -> None:
        super().__init__()
        self.m = m

    def forward(self, h: Tensor, s: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        h2, pm, _ = self.m.step(h, s, action)
        return h2, pm


class PosteriorRole(nn.Module):
    """(h, embed) -> posterior mean: the `posterior` role."""

    def __init__(self, m: RSSM) -> None:
        super().__init__()
        self.m = m

    def forward(self, h: Tensor, embed: Tensor) -> Tensor:
        return self.m.posterior(h, embed)[0]


class MarginRole(nn.Module):
    """feat -> l(feat): the `margin` role."""

    def __init__(self, m: RSSM) -> None:
        super().__init__()
        self.m = m

    def forward(self, feat: Tensor) -> Tensor:
        return self.m.margin_head(feat).squeeze(-1)
