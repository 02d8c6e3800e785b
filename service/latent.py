"""The world model as the filter sees it: typed calls on a verified bundle's networks.

Each method takes and returns one episode's vectors (no batch axis) and hides the batch axis the
ONNX graphs carry, so the filter reads like the algorithm in docs/design.md.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from service.bundle import Bundle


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
        self._h0 = np.zeros(self.deter_size, dtype=np.float32)

    def initial(self) -> np.ndarray:
        return self._h0.copy()

    def embed(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        feeds = {k: v[None] for k, v in obs.items()}
        return self._s["encoder"].run(None, feeds)[0][0]

    def dynamics(
        self, h: np.ndarray, s: np.ndarray, a: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """h' = GRU(h, s, a) and the prior summary of s' given h'."""
        h2, prior = self._s["dynamics"].run(
            None, {"h": h[None], "s": s[None], "action": a.astype(np.float32)[None]}
        )
        return h2[0], prior[0]

    def posterior(self, h: np.ndarray, embed: np.ndarray) -> np.ndarray:
        return self._s["posterior"].run(None, {"h": h[None], "embed": embed[None]})[0][0]

    def value_and_grad(self, feat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Batched: feat [B, F] -> (V [B], dV/dfeat [B, F])."""
        v, g = self._s["value"].run(None, {"feat": feat})
        return v.reshape(-1), g

    def policy(self, feat: np.ndarray) -> np.ndarray:
        a = self._s["policy"].run(None, {"feat": feat[None]})[0][0]
        return np.clip(a, self.action_low, self.action_high)

    def has(self, role: str) -> bool:
        return role in self._s

    def margin(self, feat: np.ndarray) -> float:
        return float(self._s["margin"].run(None, {"feat": feat[None]})[0].reshape(-1)[0])

    def critic(self, feat: np.ndarray, a: np.ndarray) -> float:
        """ACoFi's Q(z, a)."""
        q = self._s["critic"].run(None, {"feat": feat[None], "action": a.astype(np.float32)[None]})
        return float(q[0].reshape(-1)[0])

    def ood(self, h: np.ndarray, s: np.ndarray, a: np.ndarray) -> float:
        """UNISafe's ensemble divergence of the transition (h, s, a)."""
        out = self._s["ood"].run(
            None, {"h": h[None], "s": s[None], "action": a.astype(np.float32)[None]})
        return float(out[0].reshape(-1)[0])

    def unisafe_value(self, feat: np.ndarray) -> float:
        return float(self._s["unisafe_value"].run(None, {"feat": feat[None]})[0].reshape(-1)[0])

    @property
    def has_decoder(self) -> bool:
        return "decoder" in self._s

    def decode(self, feats: np.ndarray) -> dict[str, np.ndarray]:
        """Batched: feat [B, F] -> each decoded image as uint8 [B, H, W, C] (for pictures)."""
        if not self.has_decoder:
            raise KeyError("the bundle has no decoder")
        sess = self._s["decoder"]
        outs = sess.run(None, {"feat": np.asarray(feats, dtype=np.float32)})
        names = [o.name for o in sess.get_outputs()]
        return {n: np.clip(np.rint(o * 255.0), 0, 255).astype(np.uint8)
                for n, o in zip(names, outs, strict=True)}

    @staticmethod
    def feat(h: np.ndarray, s: np.ndarray) -> np.ndarray:
        return np.concatenate([h, s]).astype(np.float32, copy=False)
