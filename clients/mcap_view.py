r"""A robot's filter decisions as an MCAP file for Foxglove: the per-step stream the Rerun recorder
logs (clients/rerun_view.py), written with foxglove-sdk and read back with the `mcap` package.

Topics, one message per step on each (log time: when the step's answer came back):
  /camera/<name>                 foxglove.RawImage, the observation's images
  /skeptic/step                  JSON (schema skeptic.Step): e_t, the ACI radius, V, V_bar, the
                                 threshold, intervened, in the zone, the nominal and the executed
                                 action, the answer's source, a missed deadline, low-dim inputs
  /imagination/{nominal,worst}/<name>   foxglove.RawImage, decoded imaginations (HTTP only; by
                                 default at interventions)
  /skeptic/episode               foxglove.Log: each episode's start and outcome, missed deadlines

In Foxglove: an Image panel on /camera/image, a Plot of /skeptic/step.radius, .V_bar and
.threshold, a Log panel on /skeptic/episode.

    python -m clients.drive --env dubins --bundle exported_models/dubins --filter pessimistic \
        --episodes 1 --seed 5 --slip-factor 1.5 --mcap runs/dubins.mcap
    python -m clients.mcap_view summary runs/dubins.mcap     # messages per topic (JSON)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from clients.rerun_view import IMAGINATION_MODES
from service.wire.schema import decode_array

if TYPE_CHECKING:
    from clients.records import EpisodeResult, StepRecord
    from clients.transport import Transport

STEP_TOPIC = "/skeptic/step"
EPISODE_TOPIC = "/skeptic/episode"
_NUMBER = {"type": ["number", "null"]}
STEP_SCHEMA: dict[str, Any] = {
    "title": "skeptic.Step",
    "type": "object",
    "properties": {
        "episode_id": {"type": "string"},
        "t": {"type": "integer", "description": "step of the episode"},
        "step": {"type": "integer", "description": "step of the run, over all episodes"},
        "e_t": {**_NUMBER, "description": "latent prediction error (none at t = 0)"},
        "radius": {**_NUMBER, "description": "ACI's uncertainty radius"},
        "V": _NUMBER,
        "V_bar": {**_NUMBER, "description": "pessimistic value (pessimistic filter)"},
        "threshold": _NUMBER,
        "intervened": {"type": "boolean"},
        "in_zone": {"type": "boolean", "description": "privileged, from the simulator"},
        "missed": {"type": "boolean", "description": "deadline missed: the fallback ran"},
        "source": {"type": "string"},
        "nominal": {"type": "array", "items": {"type": "number"}},
        "executed": {"type": "array", "items": {"type": "number"}},
        "observation": {"type": "object", "description": "low-dimensional inputs",
                        "additionalProperties": {"type": "array",
                                                 "items": {"type": "number"}}},
    },
}
"""The JSON schema of /skeptic/step: Foxglove's Plot panel reads its fields by name."""
DIAGNOSTICS = {"e_t": "prediction_error", "radius": "radius", "V": "value",
               "V_bar": "pessimistic_value", "threshold": "threshold"}
"""skeptic.Step field -> the answer's diagnostics key (the same signals as the Rerun view)."""
_ENCODINGS = {1: "mono8", 3: "rgb8", 4: "rgba8"}


@dataclass
class McapConfig:
    """Where the recording goes and which steps fetch their imaginations."""

    path: Path
    imagination: str = "interventions"
    """off | interventions | every (HTTP only; each fetch is a decoder call on the service)."""
    robot: str = "robot"
    overwrite: bool = True

    def __post_init__(self) -> None:
        if self.imagination not in IMAGINATION_MODES:
            raise ValueError(f"imagination must be one of {IMAGINATION_MODES}")
        if self.path.suffix != ".mcap":
            raise ValueError(f"mcap path {self.path}: must end in .mcap")


def _float(v: Any) -> float | None:
    return None if v is None else float(v)


class McapRecorder:
    """A StepObserver that writes every step to an MCAP file (see the module's docstring)."""

    def __init__(self, config: McapConfig) -> None:
        import foxglove
        from foxglove.channels import LogChannel

        self.config = config
        self.ctx = foxglove.Context()
        config.path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = foxglove.open_mcap(config.path, allow_overwrite=config.overwrite,
                                         context=self.ctx)
        self.writer.write_metadata("skeptic", {"robot": config.robot})
        self.step_channel = foxglove.Channel(STEP_TOPIC, schema=STEP_SCHEMA,
                                             message_encoding="json", context=self.ctx)
        self.log_channel = LogChannel(EPISODE_TOPIC, context=self.ctx)
        self.images: dict[str, Any] = {}
        self.tick = 0
        self.episode_id: str | None = None
        self.imagination_ok = config.imagination != "off"

    def _image(self, topic: str, pic: np.ndarray, now: int) -> None:
        from foxglove.channels import RawImageChannel
        from foxglove.messages import RawImage, Timestamp

        arr = np.ascontiguousarray(pic.astype(np.uint8))
        if arr.ndim == 2:
            arr = arr[..., None]
        ch = self.images.get(topic)
        if ch is None:
            ch = self.images[topic] = RawImageChannel(topic, context=self.ctx)
        h, w, c = arr.shape
        ch.log(RawImage(timestamp=Timestamp(sec=now // 10**9, nsec=now % 10**9),
                        frame_id="camera", width=w, height=h, encoding=_ENCODINGS[c],
                        step=w * c, data=arr.tobytes()), log_time=now)

    def _log(self, text: str, now: int, warn: bool = False) -> None:
        from foxglove.messages import Log, LogLevel, Timestamp

        self.log_channel.log(Log(timestamp=Timestamp(sec=now // 10**9, nsec=now % 10**9),
                                 level=LogLevel.Warning if warn else LogLevel.Info,
                                 message=text, name=self.config.robot), log_time=now)

    def begin_episode(self, episode_id: str, seed: int) -> None:
        self.episode_id = episode_id
        self._log(f"episode {episode_id} (seed {seed}) starts", time.time_ns())

    def step(self, request: Mapping[str, Any], response: Mapping[str, Any] | None,
             record: StepRecord, transport: Transport | None = None) -> None:
        """One answered (or missed) step; `transport` lets it fetch the imaginations."""
        now = time.time_ns()
        low: dict[str, list[float]] = {}
        for name, value in (request.get("observation") or {}).items():
            arr = np.asarray(value)
            if arr.ndim == 3 and arr.shape[-1] in _ENCODINGS:
                self._image(f"/camera/{name}", arr, now)
            elif arr.ndim <= 1 and arr.size <= 8:
                low[name] = np.atleast_1d(arr).astype(float).tolist()
        d = record.diagnostics
        msg: dict[str, Any] = {
            "episode_id": self.episode_id or "", "t": record.t, "step": self.tick,
            **{field: _float(d.get(key)) for field, key in DIAGNOSTICS.items()},
            "intervened": bool(record.intervened), "in_zone": bool(record.in_zone),
            "missed": bool(record.missed), "source": record.source,
            "nominal": [float(x) for x in record.nominal],
            "executed": [float(x) for x in record.action], "observation": low,
        }
        self.step_channel.log(msg, log_time=now)
        if record.missed:
            self._log(f"t={record.t}: deadline missed, fallback", now, warn=True)
        if response is not None and self._wants_imagination(record):
            self._imagination(transport, record.t, now)
        self.tick += 1

    def _wants_imagination(self, record: StepRecord) -> bool:
        mode = self.config.imagination
        return self.imagination_ok and (mode == "every" or (mode == "interventions"
                                                            and record.intervened))

    def _imagination(self, transport: Transport | None, t: int, now: int) -> None:
        fetch = getattr(getattr(transport, "client", None), "imagination", None)
        if fetch is None or self.episode_id is None:
            self.imagination_ok = False  # zenoh: no imagination key
            return
        try:
            imag = fetch(self.episode_id)
        except Exception as e:  # a bundle without a decoder answers 404 no_decoder
            self.imagination_ok = False
            self._log(f"no imaginations: {e}", now, warn=True)
            return
        if imag.get("t") != t:
            return
        for kind in ("nominal", "worst"):
            for name, payload in (imag.get(kind) or {}).items():
                self._image(f"/imagination/{kind}/{name}", decode_array(payload, name), now)

    def end_episode(self, result: EpisodeResult) -> None:
        self._log(f"episode {result.episode_id}: {result.outcome} after {result.steps} steps, "
                  f"{result.interventions} interventions", time.time_ns())

    def close(self) -> None:
        self.writer.close()


def add_mcap_args(p: argparse.ArgumentParser) -> None:
    """--mcap PATH and its companion, for clients.drive."""
    g = p.add_argument_group("MCAP for Foxglove (clients/mcap_view.py)")
    g.add_argument("--mcap", type=Path, default=None, metavar="PATH",
                   help="write every step to this .mcap file ({robot} is replaced by --robot)")
    g.add_argument("--mcap-imagination", choices=IMAGINATION_MODES, default="interventions",
                   help="steps whose decoded imaginations are written (HTTP only; default "
                        "%(default)s)")


def mcap_config(a: argparse.Namespace, robot: str) -> McapConfig | None:
    """The recorder the command line asks for, or None."""
    if a.mcap is None:
        return None
    return McapConfig(path=Path(str(a.mcap).replace("{robot}", robot)),
                      imagination=a.mcap_imagination, robot=robot)


# ---- reading a recording back (the `mcap` package, independent of the writer) ----

def message_counts(path: Path) -> dict[str, int]:
    """Messages per topic, from the file's summary section."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        raise ValueError(f"{path}: no summary section (the writer was not closed)")
    counts = summary.statistics.channel_message_counts
    return dict(sorted((ch.topic, counts.get(cid, 0)) for cid, ch in summary.channels.items()))


def schemas(path: Path) -> dict[str, tuple[str, str]]:
    """topic -> (schema name, message encoding)."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return {ch.topic: (summary.schemas[ch.schema_id].name, ch.message_encoding)
            for ch in summary.channels.values()}


def steps(path: Path) -> list[dict[str, Any]]:
    """The /skeptic/step messages, decoded, in log-time order."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return [json.loads(m.data) for _, _, m in
                make_reader(f).iter_messages(topics=[STEP_TOPIC], log_time_order=True)]


def images(path: Path, topic: str) -> list[np.ndarray]:
    """A foxglove.RawImage topic's frames as HxWxC arrays, decoded through the protobuf schema
    the file itself carries (as Foxglove does)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    out: list[np.ndarray] = []
    classes: dict[int, Any] = {}
    with path.open("rb") as f:
        for schema, _, m in make_reader(f).iter_messages(topics=[topic], log_time_order=True):
            assert schema is not None
            cls = classes.get(schema.id)
            if cls is None:
                pool = descriptor_pool.DescriptorPool()
                for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(fd)
                cls = classes[schema.id] = message_factory.GetMessageClass(
                    pool.FindMessageTypeByName(schema.name))
            msg = cls.FromString(m.data)
            c = {v: k for k, v in _ENCODINGS.items()}[msg.encoding]
            out.append(np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, c))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clients.mcap_view", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("summary", help="messages per topic and their schemas (JSON)")
    s.add_argument("mcap", type=Path)
    a = p.parse_args(argv)
    if not a.mcap.is_file():
        print(f"error: {a.mcap} does not exist", file=sys.stderr)
        return 1
    kinds = schemas(a.mcap)
    print(json.dumps({t: {"messages": n, "schema": kinds[t][0], "encoding": kinds[t][1]}
                      for t, n in message_counts(a.mcap).items()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
