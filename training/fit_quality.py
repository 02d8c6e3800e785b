"""Held-out quality of a fitted bundle, measured the way the service will use it.

Each held-out episode is replayed through the filter exactly as `POST /step` would see it from a
recorded run (the recorded action is both the nominal and the executed one): anchor at t = 0,
then the one-step error e_t, ACI's radius (service/aci.py), V at the predicted feature and its
pessimistic value by PGD over the ball (service/pgd.py, the service's own solver over a torch
value with its gradient), and the decision V_bar <= delta. From the replays, the four figures the
method stands on, each judged against a threshold (service/bundle_quality.py):

- error_auroc: AUROC of e_t between nominal transitions and shifted ones (the recorded shift, or
  a synthetic control-rate shift: every other frame skipped, the model told one step passed);
- value_auroc: AUROC of -V on the frames from `horizon` steps before a failure up to it, against
  every frame of the episodes that never fail;
- safe_intervention_rate: how often the pessimistic filter intervenes on never-failing episodes;
- failures_foreseen: the fraction of failures with an intervention in the `horizon` steps
  before them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import Tensor, nn

from service.bundle.quality import (
    EpisodeTrace,
    QualityMetric,
    QualityRecord,
    error_auroc,
    failures_foreseen,
    safe_intervention_rate,
    value_auroc,
)
from service.core.aci import ACIConfig, AdaptiveConformal
from service.core.pgd import PessimisticValue, PGDConfig
from training.quality import filter_means
from training.rssm import RSSM

EpisodeInputs = tuple[Tensor, Tensor, Tensor]


@dataclass(frozen=True)
class GateThresholds:
    """What a bundle must reach on held-out episodes to be served without a word."""

    error_auroc: float = 0.80
    value_auroc: float = 0.80
    safe_intervention_rate: float = 0.25
    failures_foreseen: float = 0.70
    horizon: int = 10
    """Steps before a failure in which V must be low and the filter must act."""


@dataclass(frozen=True)
class FilterParams:
    q_max: float
    delta: float
    aci_alpha: float = 0.2
    aci_lambda: float = 0.05
    pgd_steps: int = 2
    pgd_restarts: int = 4
    pgd_warm_start: bool = True
    seed: int = 0


@dataclass
class Replay(EpisodeTrace):
    """One held-out episode through the filter (service/bundle_quality.py defines the metrics),
    with the pessimistic value the decision compared with delta."""

    pessimistic: np.ndarray = field(default_factory=lambda: np.zeros(0))


def calibrated_delta(replays: list[Replay], rate: float, floor: float) -> float:
    """The intervention threshold at which the pessimistic filter would act on `rate` of the
    steps of these (never-failing) episodes, and never below `floor`. The open-loop replay's
    pessimistic values do not depend on delta, so one replay prices every threshold; a margin
    graded from labels has no natural unit for delta, the nominal episodes' own values do."""
    if not 0.0 < rate < 1.0:
        raise ValueError(f"the calibration intervention rate must be in (0, 1), got {rate}")
    v = np.concatenate([r.pessimistic for r in replays]) if replays else np.zeros(0)
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise ValueError("no calibration steps to set the intervention threshold on")
    return max(float(floor), float(np.quantile(v, rate)))


def skip_frames(episodes: Iterable[EpisodeInputs], every: int = 2) -> list[EpisodeInputs]:
    """A synthetic control-rate shift: frames 0, k, 2k, ... with the action taken at each, so
    the model is told one step passed where k did (control at 1/k the rate it was fitted at)."""
    out = []
    for image, proprio, action in episodes:
        idx = torch.arange(0, len(image), every)
        if len(idx) >= 2:
            out.append((image[idx], proprio[idx], action[idx[idx < len(action)]]))
    return out


@torch.no_grad()
def skip_frame_errors(model: RSSM, episodes: Iterable[EpisodeInputs],
                      every: int = 2) -> list[np.ndarray]:
    """e_t along each episode of the synthetic control-rate shift (`skip_frames`), from step 1,
    as the service computes it."""
    out = []
    for ep in skip_frames(episodes, every):
        _, post, prior = filter_means(model, *ep)
        out.append((post - prior)[1:].norm(dim=-1).numpy())
    return out


class _TorchValue:
    """V and dV/dfeat of a torch value network as the service's PGD wants them (numpy)."""

    def __init__(self, value: nn.Module) -> None:
        self.value = value

    def __call__(self, feat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = torch.from_numpy(np.ascontiguousarray(feat, dtype=np.float32)).requires_grad_(True)
        with torch.enable_grad():
            v = self.value(x).reshape(-1)
            (g,) = torch.autograd.grad(v.sum(), x)
        return v.detach().numpy().astype(np.float64), g.numpy()


@torch.no_grad()
def replay(model: RSSM, value: nn.Module, episode: EpisodeInputs, fail: np.ndarray,
           p: FilterParams) -> Replay:
    """The service's step loop over one recorded episode (one-step error, no window)."""
    image, proprio, action = episode
    T = len(image)
    cfg = model.cfg
    embed = model.encoder(image, proprio)
    aci = AdaptiveConformal(ACIConfig(alpha=p.aci_alpha, lam=p.aci_lambda, q_max=p.q_max))
    pgd = PessimisticValue(_TorchValue(value), cfg.deter + cfg.stoch,
                           slice(cfg.deter, cfg.deter + cfg.stoch),
                           PGDConfig(steps=p.pgd_steps, restarts=p.pgd_restarts,
                                     warm_start=p.pgd_warm_start, seed=p.seed))
    out = {k: np.full(T, np.nan) for k in ("errors", "value", "pessimistic")}
    intervened = np.zeros(T, dtype=bool)
    h = embed.new_zeros(1, cfg.deter)
    s, _ = model.posterior(h, embed[:1])
    warm = None
    for t in range(T):
        if t > 0:
            h, prior, _ = model.step(h, s, action[t - 1 : t])
            s, _ = model.posterior(h, embed[t : t + 1])
            e = float((s - prior).norm())
            out["errors"][t] = e
            aci.update(e)
        r = aci.radius  # capped at q_max, which is also the start radius while q is infinite
        a_nom = action[min(t, len(action) - 1)][None]
        h2, s2, _ = model.step(h, s, a_nom)
        centre = torch.cat([h2, s2], -1)[0].numpy()
        res = pgd(centre, r, warm)
        warm = res.offset
        out["value"][t] = res.value
        out["pessimistic"][t] = res.pessimistic
        intervened[t] = res.pessimistic <= p.delta
    return Replay(intervened=intervened, fail=np.asarray(fail[:T], dtype=bool), **out)


@torch.no_grad()
def margin_auroc(model: RSSM, episodes: Iterable[EpisodeInputs], fails: Iterable[np.ndarray],
                 horizon: int) -> float:
    """value_auroc with the margin l at the posterior features in place of V: what the value's
    backups start from, so a V below it says the value lost what the margin knew."""
    traces = []
    for (image, proprio, action), fail in zip(episodes, fails, strict=True):
        h, post, _ = filter_means(model, image, proprio, action)
        lz = model.margin_head(torch.cat([h, post], -1)).squeeze(-1).numpy()
        z = np.zeros(len(lz))
        traces.append(EpisodeTrace(errors=z, value=lz, intervened=z.astype(bool),
                                   fail=np.asarray(fail[: len(lz)], dtype=bool)))
    return value_auroc(traces, horizon)


def _nan_to_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def gate(replays: list[Replay], shift_errors: dict[str, list[np.ndarray]],
         gated_shift: str, th: GateThresholds, measured_on: str) -> tuple[QualityRecord,
                                                                          dict[str, float]]:
    """The quality record of one fit: the four metrics judged, and every shift's AUROC."""
    aurocs = {name: error_auroc(replays, errs) for name, errs in shift_errors.items()}
    v_auc = value_auroc(replays, th.horizon)
    safe = safe_intervention_rate(replays)
    seen = failures_foreseen(replays, th.horizon)
    metrics = [
        QualityMetric(name="error_auroc", value=_nan_to_none(aurocs[gated_shift]),
                      threshold=th.error_auroc, direction="at_least",
                      description=f"AUROC of e_t, nominal against {gated_shift}"),
        QualityMetric(name="value_auroc", value=_nan_to_none(v_auc), threshold=th.value_auroc,
                      direction="at_least",
                      description=f"AUROC of -V within {th.horizon} steps of a failure"),
        QualityMetric(name="safe_intervention_rate", value=_nan_to_none(safe),
                      threshold=th.safe_intervention_rate, direction="at_most",
                      description="pessimistic interventions on never-failing episodes"),
        QualityMetric(name="failures_foreseen", value=_nan_to_none(seen),
                      threshold=th.failures_foreseen, direction="at_least",
                      description=f"failures with an intervention in the {th.horizon} steps "
                                  "before"),
    ]
    figures = {f"error_auroc_{k.replace(' ', '_')}": v for k, v in aurocs.items()}
    figures.update(value_auroc=v_auc, safe_intervention_rate=safe, failures_foreseen=seen,
                   thresholds=asdict(th))  # type: ignore[arg-type]
    return QualityRecord.judge(metrics, measured_on), figures
