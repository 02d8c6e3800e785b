r"""A robot's filter decisions in Rerun: per step, on one timeline, what the camera saw, e_t, ACI's
radius, V and V_bar against the threshold, the intervention, the nominal and the executed action,
and (for bundles with a decoder) the decoded nominal and worst-case imaginations.

The recorder is a client-side observer of the episode loop (clients/episode.py `StepObserver`):
it sees the request the robot sent (so the images, which the service's diagnostics key does not
carry) and the answer it got, over any transport. Imaginations come from the service's
`GET /episodes/{id}/imagination` right after the step, so over HTTP only.

Targets (`--rerun`, repeatable): a path ending in .rrd (written headless), a Rerun gRPC URL
(rerun+http://HOST:PORT/proxy: a running viewer or `rerun --serve-web` relay), or `serve` (this
process hosts the web viewer that the rerun-sdk wheel ships, on --rerun-web-port).

    python -m clients.drive --env dubins --bundle exported_models/dubins --filter pessimistic \
        --episodes 1 --seed 2 --slip-factor 1.5 --rerun runs/dubins.rrd
    python -m clients.rerun_view summary runs/dubins.rrd
    python -m clients.rerun_view serve runs/dubins.rrd        # http://127.0.0.1:9090
    python -m clients.rerun_view screenshot runs/dubins.rrd --out dubins_rerun.png
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from service.wire.schema import decode_array

if TYPE_CHECKING:
    import rerun as rr

    from clients.records import EpisodeResult, StepRecord
    from clients.transport import Transport

IMAGINATION_MODES: tuple[str, ...] = ("off", "interventions", "every")
TIMELINE = "step"
"""The one timeline: steps counted over the whole run, so that episodes follow each other."""
EPISODE_TIMELINE = "t"

SCALARS: dict[str, tuple[str, tuple[int, int, int]]] = {
    # entity -> (diagnostics key, colour)
    "aci/e_t": ("prediction_error", (230, 120, 20)),
    "aci/radius": ("radius", (40, 110, 220)),
    "safety/V": ("value", (30, 160, 60)),
    "safety/V_bar": ("pessimistic_value", (200, 40, 40)),
    "safety/threshold": ("threshold", (120, 120, 120)),
}
"""The diagnostics each step logs as a time series; the plots group them by their root."""


@dataclass
class RerunConfig:
    """Where the recording goes and what it fetches besides the step's answer."""

    targets: list[str] = field(default_factory=list)
    """.rrd paths, rerun+http:// URLs, or "serve"; empty: no recording."""
    imagination: str = "interventions"
    """off | interventions | every: steps whose decoded imaginations are fetched (HTTP only;
    each fetch is a decoder call on the service, so `every` costs a 15 Hz loop time)."""
    web_port: int = 9090
    grpc_port: int = 9876
    bind: str = "127.0.0.1"
    application_id: str = "skeptic"
    robot: str = "robot"

    def __post_init__(self) -> None:
        if self.imagination not in IMAGINATION_MODES:
            raise ValueError(f"imagination must be one of {IMAGINATION_MODES}")
        for t in self.targets:
            if not (t == "serve" or t.endswith(".rrd") or t.startswith(("rerun://", "rerun+"))):
                raise ValueError(f"rerun target {t!r}: a path ending in .rrd, a rerun+http:// "
                                 "URL, or serve")


def blueprint() -> Any:
    """The operator's layout: camera and imaginations on the left, the signals on the right."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="camera", name="camera"),
                rrb.Horizontal(
                    rrb.Spatial2DView(origin="imagination/nominal", name="nominal imagination"),
                    rrb.Spatial2DView(origin="imagination/worst", name="worst case (PGD)"),
                ),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="aci", name="e_t and ACI radius"),
                rrb.TimeSeriesView(origin="safety", name="V, V_bar and the threshold"),
                rrb.TimeSeriesView(origin="decision", name="intervened, in the zone"),
                rrb.TimeSeriesView(origin="action", name="nominal and executed action"),
            ),
            column_shares=[2, 3],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


class RerunRecorder:
    """A StepObserver that logs every step to a Rerun recording (see the module's docstring)."""

    def __init__(self, config: RerunConfig) -> None:
        import rerun as rr

        self.config = config
        self.rec: rr.RecordingStream = rr.RecordingStream(config.application_id)
        self.rec.send_recording_name(config.robot)
        self.tick = 0
        self.episode_id: str | None = None
        self.imagination_ok = config.imagination != "off"
        self.urls: list[str] = []
        self._connect()
        self._static()

    def _connect(self) -> None:
        import rerun as rr

        sinks: list[Any] = []
        for t in self.config.targets:
            if t.endswith(".rrd"):
                Path(t).parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(t))
            elif t != "serve":
                sinks.append(rr.GrpcSink(t))
        if sinks:
            self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        if "serve" in self.config.targets:
            uri = self.rec.serve_grpc(bind_ip=self.config.bind, grpc_port=self.config.grpc_port,
                                      default_blueprint=blueprint())
            rr.serve_web_viewer(bind_ip=self.config.bind, web_port=self.config.web_port,
                                open_browser=False, connect_to=uri)
            self.urls.append(f"http://{self.config.bind}:{self.config.web_port}")

    def _static(self) -> None:
        import rerun as rr

        for entity, (key, colour) in SCALARS.items():
            self.rec.log(entity, rr.SeriesLines(colors=[colour], names=[key]), static=True)
        self.rec.log("decision/intervened", rr.SeriesLines(colors=[[200, 40, 40]],
                                                           names=["intervened"]), static=True)
        self.rec.log("decision/in_zone", rr.SeriesLines(colors=[[140, 80, 200]],
                                                        names=["in the zone (sim)"]), static=True)

    def begin_episode(self, episode_id: str, seed: int) -> None:
        import rerun as rr

        self.episode_id = episode_id
        self._time(0)
        self.rec.log("episode", rr.TextLog(f"episode {episode_id} (seed {seed}) starts"))

    def _time(self, t: int) -> None:
        self.rec.set_time(TIMELINE, sequence=self.tick)
        self.rec.set_time(EPISODE_TIMELINE, sequence=t)

    def step(self, request: Mapping[str, Any], response: Mapping[str, Any] | None,
             record: StepRecord, transport: Transport | None = None) -> None:
        """One answered (or missed) step; `transport` lets it fetch the imaginations."""
        import rerun as rr

        self._time(record.t)
        for name, value in (request.get("observation") or {}).items():
            arr = np.asarray(value)
            if arr.ndim == 3 and arr.shape[-1] in (1, 3, 4):
                self.rec.log(f"camera/{name}", rr.Image(arr.astype(np.uint8)))
            elif arr.ndim <= 1 and arr.size <= 8:
                for i, v in enumerate(np.atleast_1d(arr).astype(float)):
                    self.rec.log(f"observation/{name}/{i}", rr.Scalars(v))
        d = record.diagnostics
        for entity, (key, _) in SCALARS.items():
            v = d.get(key)
            if v is not None:
                self.rec.log(entity, rr.Scalars(float(v)))
        self.rec.log("decision/intervened", rr.Scalars(float(record.intervened)))
        self.rec.log("decision/in_zone", rr.Scalars(float(record.in_zone)))
        for label, xs in (("nominal", record.nominal), ("executed", record.action)):
            for i, v in enumerate(xs):
                self.rec.log(f"action/{label}/{i}", rr.Scalars(float(v)))
        if record.missed:
            self.rec.log("episode", rr.TextLog(f"t={record.t}: deadline missed, fallback",
                                               level=rr.TextLogLevel.WARN))
        if response is not None and self._wants_imagination(record):
            self._imagination(transport, record.t)
        self.tick += 1

    def _wants_imagination(self, record: StepRecord) -> bool:
        mode = self.config.imagination
        return self.imagination_ok and (mode == "every" or (mode == "interventions"
                                                            and record.intervened))

    def _imagination(self, transport: Transport | None, t: int) -> None:
        """The decoded nominal and worst-case imagination of step t, if the service has them."""
        import rerun as rr

        fetch = getattr(getattr(transport, "client", None), "imagination", None)
        if fetch is None or self.episode_id is None:
            self.imagination_ok = False  # zenoh: no imagination key
            return
        try:
            imag = fetch(self.episode_id)
        except Exception as e:  # a bundle without a decoder answers 404 no_decoder
            self.imagination_ok = False
            self.rec.log("episode", rr.TextLog(f"no imaginations: {e}",
                                               level=rr.TextLogLevel.WARN))
            return
        if imag.get("t") != t:
            return
        for kind in ("nominal", "worst"):
            for name, payload in (imag.get(kind) or {}).items():
                pic = decode_array(payload, name)
                self.rec.log(f"imagination/{kind}/{name}", rr.Image(pic.astype(np.uint8)))

    def end_episode(self, result: EpisodeResult) -> None:
        import rerun as rr

        self.rec.log("episode", rr.TextLog(
            f"episode {result.episode_id}: {result.outcome} after {result.steps} steps, "
            f"{result.interventions} interventions"))

    def close(self) -> None:
        self.rec.flush()
        if not any(t == "serve" for t in self.config.targets):
            self.rec.disconnect()


def add_rerun_args(p: argparse.ArgumentParser) -> None:
    """--rerun TARGET (repeatable) and its companions, for clients.drive."""
    g = p.add_argument_group("Rerun view (clients/rerun_view.py)")
    g.add_argument("--rerun", action="append", default=None, metavar="TARGET",
                   help="record every step to Rerun: a .rrd path ({robot} is replaced by "
                        "--robot), a rerun+http://HOST:PORT/proxy viewer, or serve (host the "
                        "web viewer); repeatable. Default: $SKEPTIC_RERUN, comma-separated "
                        "(off: none)")
    g.add_argument("--rerun-imagination", choices=IMAGINATION_MODES, default="interventions",
                   help="steps whose decoded imaginations are logged (HTTP only; default "
                        "%(default)s)")
    g.add_argument("--rerun-web-port", type=int, default=9090)
    g.add_argument("--rerun-bind", default="127.0.0.1",
                   help="with serve: the address the viewer binds (0.0.0.0 in a container)")


def rerun_config(a: argparse.Namespace, robot: str) -> RerunConfig | None:
    """The recorder the command line asks for, or None (no --rerun, SKEPTIC_RERUN unset/off)."""
    targets = a.rerun
    if targets is None:
        env = os.environ.get("SKEPTIC_RERUN", "").strip()
        targets = [] if env in ("", "off") else env.split(",")
    targets = [t.replace("{robot}", robot) for t in targets if t != "off"]
    if not targets:
        return None
    return RerunConfig(targets=targets, imagination=a.rerun_imagination,
                       web_port=a.rerun_web_port, bind=a.rerun_bind, robot=robot)


# ---- reading a recording back ----

def series_lengths(path: Path) -> dict[str, int]:
    """Rows per entity of the first recording in an .rrd file (static rows not counted)."""
    from rerun.chunk import RrdReader

    counts: Counter[str] = Counter()
    for chunk in RrdReader(path).stream():
        if not chunk.is_static:
            counts[chunk.entity_path] += chunk.num_rows
    return dict(sorted(counts.items()))


def scalar_series(path: Path, entity: str) -> dict[int, float]:
    """{step: value} of one scalar entity, e.g. "/aci/radius"."""
    from rerun.chunk import RrdReader

    out: dict[int, float] = {}
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        steps = batch.column(TIMELINE).to_pylist()
        values = batch.column("Scalars:scalars").to_pylist()
        for s, v in zip(steps, values, strict=True):
            out[int(s)] = float(v[0])
    return dict(sorted(out.items()))


# ---- the web viewer and a screenshot of it ----

def rerun_cli() -> list[str]:
    """The viewer binary the rerun-sdk wheel ships, run through this interpreter."""
    return [sys.executable, "-m", "rerun"]


class WebViewer:
    """`rerun --serve-web FILE`: the web viewer plus a relay that serves the file, as a child."""

    def __init__(self, rrd: Path, web_port: int = 9090, grpc_port: int = 9876,
                 bind: str = "127.0.0.1") -> None:
        self.rrd, self.web_port, self.grpc_port, self.bind = rrd, web_port, grpc_port, bind
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        relay = f"rerun%2Bhttp%3A%2F%2F{self.bind}%3A{self.grpc_port}%2Fproxy"
        return f"http://{self.bind}:{self.web_port}/?url={relay}"

    def start(self) -> WebViewer:
        # its own process group: `python -m rerun` runs the viewer binary as a child, which
        # must stop with it
        self.proc = subprocess.Popen(
            [*rerun_cli(), "--serve-web", str(self.rrd), "--web-viewer-port", str(self.web_port),
             "--port", str(self.grpc_port), "--bind", self.bind],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        return self

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()

    def __enter__(self) -> WebViewer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m clients.rerun_view", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("summary", help="rows per entity of a recording (JSON)")
    s.add_argument("rrd", type=Path)
    v = sub.add_parser("serve", help="host the web viewer on a recording until interrupted")
    v.add_argument("rrd", type=Path)
    v.add_argument("--web-port", type=int, default=9090)
    v.add_argument("--grpc-port", type=int, default=9876)
    v.add_argument("--bind", default="127.0.0.1")
    sc = sub.add_parser("screenshot", help="the web viewer on a recording, in headless Chromium")
    sc.add_argument("rrd", type=Path)
    sc.add_argument("--out", type=Path, required=True)
    sc.add_argument("--web-port", type=int, default=9090)
    sc.add_argument("--grpc-port", type=int, default=9876)
    sc.add_argument("--width", type=int, default=1600)
    sc.add_argument("--height", type=int, default=1000)
    sc.add_argument("--settle", type=float, default=8.0, metavar="SECONDS",
                    help="wait this long after the page drew something (default %(default)s)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if not a.rrd.is_file():
        print(f"error: {a.rrd} does not exist", file=sys.stderr)
        return 1
    if a.cmd == "summary":
        print(json.dumps(series_lengths(a.rrd), indent=2))
        return 0
    if a.cmd == "serve":
        with WebViewer(a.rrd, a.web_port, a.grpc_port, a.bind) as viewer:
            print(f"web viewer: {viewer.url}", flush=True)
            try:
                assert viewer.proc is not None
                viewer.proc.wait()
            except KeyboardInterrupt:
                pass
        return 0
    from clients.screenshot import ScreenshotError, screenshot

    with WebViewer(a.rrd, a.web_port, a.grpc_port) as viewer:
        try:
            shot = screenshot(viewer.url, a.out, width=a.width, height=a.height,
                              settle_s=a.settle)
        except ScreenshotError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
    print(f"wrote {a.out} ({shot.distinct_colours} colours, {shot.busy_fraction:.1%} of the "
          "pixels off the background)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
