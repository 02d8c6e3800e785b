"""Every setting of `python -m service`, as one typed tree: where a knob is defined, once.

`ServiceSettings` is a frozen dataclass whose fields are its sections (`[bundle]`, `[filter]`,
`[episodes]`, `[access]`, `[engine]`, `[http]`, `[zenoh]`, `[watchdog]`, `[audit]`,
`[process]`); each section is a frozen dataclass whose fields carry the default, a one-line help
(`metadata["help"]`) and, where the flat flag is not the field's name, the flag
(`metadata["flag"]`), and whose `__post_init__` checks them, raising a ValueError that starts
with the field's name. The sections the rooms below already had are those rooms' own classes
(the engine's `EngineConfig`, the watchdog's `WatchdogSettings`, the zenoh session's
`ZenohSettings`, the core's `FilterOverrides`), so no default or check is restated here. The
command line, the environment and the TOML file are generated from this tree
(service/fronts/settings_sources.py); the parts of the process read their section of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from service.core.settings import FilterOverrides
from service.engine.audit import DEFAULT_SEGMENT_BYTES
from service.engine.config import EngineConfig
from service.engine.episodes import StoreConfig
from service.fronts.zenoh_session import ZenohSettings
from service.ops.collector import YOUNG_THRESHOLD
from service.ops.watchdog import WatchdogSettings

FLAG_PREFIX: dict[str, str] = {"zenoh": "zenoh-", "audit": "audit-"}
"""A section's flags are its fields' names, dashed, after this prefix (none for the others):
the flat flags operators and compose already use (`--zenoh-connect`, `--max-batch`)."""

LOG_LEVELS = ("debug", "info", "warning", "error", "critical")


@dataclass(frozen=True)
class BundleSettings:
    path: Path | None = field(default=None, metadata={
        "flag": "bundle", "required": True, "help": "bundle folder (with manifest.json)"})
    trusted_key: Path | None = field(default=None, metadata={
        "flag": "trusted-key", "metavar": "PEM",
        "help": "refuse a bundle whose manifest.sig does not verify against this ed25519 public "
                "key (committed bundles: keys/skeptic-bundles.pub)"})
    """Public key (PEM) the bundle's signature must verify against; None loads it unverified."""
    allow_weak: bool = field(default=False, metadata={
        "flag": "allow-weak-bundle",
        "help": "serve a bundle whose held-out quality verdict is weak (refused otherwise); "
                "answers, GET /model and /metrics then say it is weak"})
    threads: int = field(default=1, metadata={
        "flag": "threads", "help": "onnxruntime intra-op threads per network"})
    encoder_threads: int = field(default=2, metadata={
        "flag": "encoder-threads", "help": "intra-op threads of the encoder, most of a batched "
                                           "step"})
    """The encoder is most of a batched step and gains from a second core; the small networks
    do not."""

    def __post_init__(self) -> None:
        for name in ("threads", "encoder_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class EpisodeSettings:
    ttl: float = field(default=StoreConfig.ttl_seconds, metadata={
        "help": "idle seconds before an episode is evicted"})
    max_episodes: int = field(default=StoreConfig.max_episodes, metadata={
        "help": "live episodes at most"})

    def __post_init__(self) -> None:
        if not self.ttl > 0:
            raise ValueError(f"ttl must be > 0, got {self.ttl}")
        if self.max_episodes < 1:
            raise ValueError(f"max_episodes must be >= 1, got {self.max_episodes}")


@dataclass(frozen=True)
class AccessSettings:
    token_file: Path | None = field(default=None, metadata={
        "flag": "token-file",
        "help": "require 'Authorization: Bearer <token>' on all but /health/* (over zenoh: the "
                "token as the request's attachment)"})
    max_episodes_per_client: int | None = field(default=None, metadata={
        "flag": "max-episodes-per-client",
        "help": "live episodes one token's client may hold (token file lines 'NAME TOKEN'; "
                "default: all with one client, three quarters with several)"})
    """None: all of them with one client, three quarters with several, so that no client takes
    every slot."""

    def __post_init__(self) -> None:
        if self.token_file is not None and not Path(self.token_file).is_file():
            raise ValueError(f"token_file {self.token_file} does not exist")
        if self.max_episodes_per_client is not None and self.max_episodes_per_client < 1:
            raise ValueError(f"max_episodes_per_client must be >= 1, got "
                             f"{self.max_episodes_per_client}")


@dataclass(frozen=True)
class HttpSettings:
    """uvicorn's face (service/fronts/http_server.py) and what the step route reads."""

    enabled: bool = field(default=True, metadata={
        "flag": "http", "help": "serve HTTP (--no-http: zenoh only, --host and --port unused)"})
    host: str = field(default="127.0.0.1", metadata={"help": "bind address (loopback only)"})
    port: int = field(default=8000, metadata={"help": "TCP port"})
    fast_path: bool = field(default=True, metadata={
        "help": "answer small POST /step requests from the HTTP parser's callbacks, without "
                "ASGI"})
    """service.fronts.http_protocol."""
    answers_per_turn: int = field(default=4, metadata={
        "metavar": "N", "help": "fast-path answers the event loop writes before it reads its "
                                "sockets again"})
    """A batch's answers do not hold up the steps arriving meanwhile (`Outbox`)."""
    parse_ms_per_turn: float = field(default=1.0, metadata={
        "metavar": "MS", "help": "milliseconds a turn the event loop spends parsing and "
                                 "submitting steps before it reads its sockets again"})
    """At least one step a turn: refusals and the next reads do not wait behind a burst of
    parses (`Intake`)."""
    header_timeout: float = field(default=10.0, metadata={
        "help": "seconds a connection may take to send a request's headers"})
    body_timeout: float = field(default=10.0, metadata={
        "help": "seconds a step's body may take to arrive"})
    keep_alive: float = field(default=5.0, metadata={
        "help": "seconds an idle keep-alive connection stays open (whole seconds, at least 1)"})
    max_connections: int | None = field(default=None, metadata={
        "help": "HTTP connections at most (default: max-episodes + 64, lowered to what "
                "RLIMIT_NOFILE allows)"})
    backlog: int = field(default=2048, metadata={"help": "the listening socket's backlog"})
    max_body_bytes: int | None = field(default=None, metadata={
        "help": "largest step body (default: what the bundle's largest request needs)"})

    def __post_init__(self) -> None:
        if not 0 < self.port < 65536:
            raise ValueError(f"port {self.port} is not a TCP port")
        for name in ("answers_per_turn", "backlog"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("parse_ms_per_turn", "header_timeout", "body_timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.keep_alive >= 1:
            raise ValueError(f"keep_alive must be >= 1 (whole seconds), got {self.keep_alive}")
        for name in ("max_connections", "max_body_bytes"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")


@dataclass(frozen=True)
class AuditSettings:
    log_dir: Path | None = field(default=None, metadata={
        "flag": "log-dir", "help": "audit log folder: JSONL segments, every answered step"})
    fsync: bool = field(default=False, metadata={
        "flag": "fsync", "help": "fsync the audit log after every batch"})
    segment_mb: float = field(default=DEFAULT_SEGMENT_BYTES / 2**20, metadata={
        "help": "the audit log starts a new segment past this size (MiB)"})

    def __post_init__(self) -> None:
        if not self.segment_mb > 0:
            raise ValueError(f"segment_mb must be > 0, got {self.segment_mb}")

    @property
    def segment_bytes(self) -> int:
        return int(self.segment_mb * 2**20)


@dataclass(frozen=True)
class ProcessSettings:
    log_level: str = field(default="info", metadata={
        "flag": "log-level", "choices": LOG_LEVELS, "help": "the process's log level"})
    gc_freeze: bool = field(default=True, metadata={
        "flag": "gc-freeze",
        "help": "once started, freeze the objects start-up built out of the garbage collector's "
                "full scans, which else pause every step"})
    """service.ops.collector."""
    gc_young_threshold: int = field(default=YOUNG_THRESHOLD, metadata={
        "flag": "gc-young-threshold", "metavar": "N",
        "help": "net new containers between the collector's young collections; 0 keeps "
                "CPython's 700"})

    def __post_init__(self) -> None:
        if self.log_level.lower() not in LOG_LEVELS:
            raise ValueError(f"log_level {self.log_level!r} is not one of {', '.join(LOG_LEVELS)}")
        if self.gc_young_threshold < 0:
            raise ValueError(f"gc_young_threshold must be >= 0, got {self.gc_young_threshold}")


@dataclass(frozen=True)
class ServiceSettings:
    """The whole process's settings; each field a section (`metadata["help"]`: its title)."""

    bundle: BundleSettings = field(default_factory=BundleSettings, metadata={
        "help": "the bundle and its networks"})
    filter: FilterOverrides = field(default_factory=FilterOverrides, metadata={
        "help": "the filter: overrides of the bundle's defaults"})
    episodes: EpisodeSettings = field(default_factory=EpisodeSettings, metadata={
        "help": "episodes held in memory"})
    access: AccessSettings = field(default_factory=AccessSettings, metadata={
        "help": "tokens and what each client may hold"})
    engine: EngineConfig = field(default_factory=EngineConfig, metadata={
        "help": "the step engine: batches and admission"})
    http: HttpSettings = field(default_factory=HttpSettings, metadata={
        "help": "HTTP (uvicorn)"})
    zenoh: ZenohSettings = field(default_factory=ZenohSettings, metadata={
        "help": "zenoh and the fleet (off unless an endpoint or --zenoh-multicast is given)"})
    watchdog: WatchdogSettings = field(default_factory=WatchdogSettings, metadata={
        "help": "the stall watchdog"})
    audit: AuditSettings = field(default_factory=AuditSettings, metadata={
        "help": "the audit log"})
    process: ProcessSettings = field(default_factory=ProcessSettings, metadata={
        "help": "the process: logs, the garbage collector"})

    def __post_init__(self) -> None:
        if not self.http.enabled and not self.zenoh.on:
            raise ValueError("http.enabled: --no-http needs a zenoh endpoint "
                             "(--zenoh-listen or --zenoh-connect)")

    @property
    def connections(self) -> int:
        """HTTP connections wanted: the setting, else one per live episode and 64 more."""
        mc = self.http.max_connections
        return mc if mc is not None else self.episodes.max_episodes + 64
