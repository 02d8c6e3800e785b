"""The world model as the filter sees it: typed, batched calls on a verified bundle's networks.

Every method takes and returns arrays with a leading batch axis (one row per episode), because
the service answers many robots' steps with one onnxruntime call per network; one episode is a
batch of one. The names follow the algorithm in docs/design.md ("The algorithm").
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from service.bundle.loader import Bundle


class LatentModel:
    def __init__(self, bundle: Bundle) -> None:
        m = bundle.manifest
        self.bundle = bundle
        self.deter_size = m.latent.deter_size
        self.stoch_size = m.latent.stoch_size
        self.feat_size = m.latent.feat_size
        self.compared = m.latent.compared_slice
        self.perturbed = m.latent.perturbed_slice
        self.action_low = np.asarray(m.action.low, dtype=np.float32)
        self.action_high = np.asarray(m.action.high, dtype=np.float32)
        self._s = bundle.sessions

    def initial(self, n: int) -> np.ndarray:
        """h_0 for n episodes."""
        return np.zeros((n, self.deter_size), dtype=np.float32)

    def embed(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """obs: name -> [B, ...] -> embed [B, E]."""
        return self._s["encoder"].run(None, dict(obs))[0]

    def dynamics(
        self, h: np.ndarray, s: np.ndarray, a: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """h' = GRU(h, s, a) and the prior summary of s' given h'."""
        h2, prior = self._s["dynamics"].run(
            None, {"h": h, "s": s, "action": a.astype(np.float32, copy=False)}
        )
        return h2, prior

    def posterior(self, h: np.ndarray, embed: np.ndarray) -> np.ndarray:
        return self._s["posterior"].run(None, {"h": h, "embed": embed})[0]

    def value_and_grad(self, feat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """feat [B, F] -> (V [B], dV/dfeat [B, F])."""
        v, g = self._s["value"].run(None, {"feat": feat})
        return v.reshape(-1), g

    def value(self, feat: np.ndarray) -> np.ndarray:
        return self.value_and_grad(feat)[0]

    def policy(self, feat: np.ndarray) -> np.ndarray:
        a = self._s["policy"].run(None, {"feat": feat})[0]
        return np.clip(a, self.action_low, self.action_high)

    def has(self, role: str) -> bool:
        return role in self._s

    def margin(self, feat: np.ndarray) -> np.ndarray:
        return self._s["margin"].run(None, {"feat": feat})[0].reshape(-1)

    def critic(self, feat: np.ndarray, a: np.ndarray) -> np.ndarray:
        """ACoFi's Q(z, a)."""
        q = self._s["critic"].run(None, {"feat": feat, "action": a.astype(np.float32, copy=False)})
        return q[0].reshape(-1)

    def ood(self, h: np.ndarray, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        """UNISafe's ensemble divergence of the transitions (h, s, a)."""
        out = self._s["ood"].run(
            None, {"h": h, "s": s, "action": a.astype(np.float32, copy=False)})
        return out[0].reshape(-1)

    def unisafe_value(self, feat: np.ndarray) -> np.ndarray:
        return self._s["unisafe_value"].run(None, {"feat": feat})[0].reshape(-1)

    @property
    def has_decoder(self) -> bool:
        return "decoder" in self._s

    def decode(self, feats: np.ndarray) -> dict[str, np.ndarray]:
        """feat [B, F] -> each decoded image as uint8 [B, H, W, C] (for pictures)."""
        if not self.has_decoder:
            raise KeyError("the bundle has no decoder")
        sess = self._s["decoder"]
        outs = sess.run(None, {"feat": np.asarray(feats, dtype=np.float32)})
        names = [o.name for o in sess.get_outputs()]
        return {n: np.clip(np.rint(o * 255.0), 0, 255).astype(np.uint8)
                for n, o in zip(names, outs, strict=True)}

    @staticmethod
    def feat(h: np.ndarray, s: np.ndarray) -> np.ndarray:
        """feat = concat(h, s) along the last axis."""
        return np.concatenate([h, s], axis=-1).astype(np.float32, copy=False)
