"""A reparametrised stochastic latent whose nominal one-step residual is white.

Why: e_t = ||s_t - s^_t||_2 weighs every stochastic coordinate alike. A fitted world model has
a few coordinates that it predicts to a fraction of a percent (those tied to measured state) and
many it barely predicts (what the posterior carries beyond the prior); the second kind set the
size of e_t on nominal steps, so a shift that moves only the first kind hardly changes the
error, and the calibrated q_max (with the PGD ball on the same coordinates) is as wide as the
noise. Measured in coordinates whitened by the nominal residuals' second moment (the error
becomes a Mahalanobis distance) a deviation counts in units of what the model usually gets
wrong in that direction, and the ball follows the same metric.

How: s_w = W s with W = Sigma^(-1/2) (Sigma = E[r r^T] of the residuals r = post - prior on the
training episodes, eigenvalues floored at `floor` times the largest). The map is linear, so it is
folded into the RSSM's own layers: the posterior's and the prior's mean outputs are multiplied by
W, and every layer that reads s reads W^-1 s_w. The folded model is the same function in new
coordinates; every later stage (margin, value, calibration, quality, export) runs unchanged, and
the service needs nothing new. `kind = "diag"` whitens each coordinate on its own.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from training.rssm import RSSM

NormKind = Literal["none", "diag", "full"]
NORM_KINDS: tuple[NormKind, ...] = ("none", "diag", "full")


@dataclass(frozen=True)
class Whitening:
    """s_w = W s and s = W_inv s_w, with the eigenvalues the transform was built from."""

    W: Tensor
    W_inv: Tensor
    eigenvalues: Tensor
    kind: NormKind

    def record(self) -> dict[str, object]:
        ev = self.eigenvalues
        return {"kind": self.kind, "eigenvalue_max": float(ev.max()),
                "eigenvalue_min": float(ev.min()),
                "condition": float(ev.max() / ev.min().clamp(min=1e-30))}


def residual_whitening(residuals: Tensor, kind: NormKind, floor: float = 1e-3) -> Whitening:
    """W from residuals [N, S] (post - prior): the inverse square root of their second moment."""
    if kind not in NORM_KINDS or kind == "none":
        raise ValueError(f"whitening kind must be 'diag' or 'full', got {kind!r}")
    r = residuals.double()
    if r.ndim != 2 or len(r) < 2:
        raise ValueError(f"need residuals [N >= 2, S], got {list(r.shape)}")
    if kind == "diag":
        var = (r**2).mean(0)
        var = var.clamp(min=floor * float(var.max()))
        W = torch.diag(var.rsqrt())
        W_inv = torch.diag(var.sqrt())
        ev = var
    else:
        sigma = r.T @ r / len(r)
        ev, U = torch.linalg.eigh(sigma)
        ev = ev.clamp(min=floor * float(ev.max()))
        W = U @ torch.diag(ev.rsqrt()) @ U.T
        W_inv = U @ torch.diag(ev.sqrt()) @ U.T
    return Whitening(W=W.float(), W_inv=W_inv.float(), eigenvalues=ev.float(), kind=kind)


@torch.no_grad()
def _mean_rows(linear: nn.Linear, size: int, W: Tensor) -> None:
    """The first `size` outputs (a Gaussian head's means) become W times themselves."""
    linear.weight[:size] = W @ linear.weight[:size]
    linear.bias[:size] = W @ linear.bias[:size]


@torch.no_grad()
def _reads_s(linear: nn.Linear, start: int, size: int, W_inv: Tensor) -> None:
    """A layer reading s at input columns [start, start + size) reads W_inv s_w instead."""
    linear.weight[:, start : start + size] = linear.weight[:, start : start + size] @ W_inv


def _first_linear(m: nn.Module) -> nn.Linear:
    for mod in m.modules():
        if isinstance(mod, nn.Linear):
            return mod
    raise TypeError(f"{type(m).__name__} has no Linear layer")


def _last_linear(m: nn.Module) -> nn.Linear:
    last = None
    for mod in m.modules():
        if isinstance(mod, nn.Linear):
            last = mod
    if last is None:
        raise TypeError(f"{type(m).__name__} has no Linear layer")
    return last


def fold(model: RSSM, w: Whitening) -> RSSM:
    """The model in whitened coordinates (in place): the same function of observations and
    actions, with s_w = W s wherever s was."""
    c = model.cfg
    S, D = c.stoch, c.deter
    _mean_rows(_last_linear(model.post_net), S, w.W)
    _mean_rows(_last_linear(model.prior_net), S, w.W)
    _reads_s(_first_linear(model.img_in), 0, S, w.W_inv)
    for head in (model.margin_head, model.proprio_head):
        _reads_s(_first_linear(head), D, S, w.W_inv)
    _reads_s(model.decoder.fc, D, S, w.W_inv)
    _reads_s(model.privileged_head, 0, S, w.W_inv)
    return model
