"""Bearer tokens, and which client each one names.

The token file holds one token per line, optionally preceded by a client name (`NAME TOKEN`; a
bare `TOKEN` is the client `default`; `#` starts a comment). A named client owns the episodes it
starts: another client's steps, GETs and ends of them are refused (403), and each client may hold
at most `max_episodes_per_client` live episodes, so one client cannot take every slot. Tokens are
compared in constant time, against every configured token whatever matches first.
"""

from __future__ import annotations

import hmac
import re
from dataclasses import dataclass
from pathlib import Path

CLIENT_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"
DEFAULT_CLIENT = "default"


@dataclass(frozen=True)
class Tokens:
    clients: tuple[tuple[bytes, str], ...]
    """(token, client name) pairs."""

    @classmethod
    def read(cls, path: Path | str) -> Tokens:
        pairs: list[tuple[bytes, str]] = []
        for n, raw in enumerate(Path(path).read_text().splitlines(), 1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split()
            if len(parts) > 2:
                raise ValueError(f"token file {path}:{n}: expected 'TOKEN' or 'NAME TOKEN'")
            name, token = (DEFAULT_CLIENT, parts[0]) if len(parts) == 1 else parts
            if not re.fullmatch(CLIENT_PATTERN, name):
                raise ValueError(f"token file {path}:{n}: client name {name!r} is not 1 to 64 "
                                 "of [A-Za-z0-9_.-]")
            pairs.append((token.encode(), name))
        if not pairs:
            raise ValueError(f"token file {path} is empty")
        if len({t for t, _ in pairs}) != len(pairs):
            raise ValueError(f"token file {path}: a token is listed twice")
        return cls(tuple(pairs))

    def client(self, given: bytes) -> str | None:
        """The client a presented token names, or None."""
        found = None
        for token, name in self.clients:
            if hmac.compare_digest(given, token):
                found = name
        return found

    @property
    def named(self) -> bool:
        """More than one client: ownership and per-client caps apply."""
        return len({n for _, n in self.clients}) > 1


def bearer(header: bytes) -> bytes:
    """The token of an `Authorization: Bearer <token>` value (or of a bare token)."""
    return header[7:] if header[:7].lower() == b"bearer " else header


def generate(path: Path) -> bool:
    """Write a fresh random token (one bare line: the client `default`, a file a robot's client
    reads whole) unless the file exists, mode 0600; True if written."""
    import os
    import secrets

    if path.exists():
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    # a complete file is linked into place (link refuses an existing name): services starting
    # together on one volume agree on the first token, and none reads a half-written file
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_urlsafe(32) + "\n")
        os.link(tmp, path)
    except FileExistsError:
        return False
    finally:
        tmp.unlink()
    return True


def main(argv: list[str] | None = None) -> int:
    """`python -m service.fronts.auth --generate FILE`: a token file for a deployment
    (compose's init container shares it with the service and the robots through a volume)."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m service.fronts.auth", description=main.__doc__)
    p.add_argument("--generate", type=Path, required=True, metavar="FILE")
    p.add_argument("--mode", type=lambda s: int(s, 8), default=None,
                   help="file mode to set afterwards, octal (e.g. 0644 for a shared volume)")
    a = p.parse_args(argv)
    wrote = generate(a.generate)
    if a.mode is not None:
        a.generate.chmod(a.mode)
    print(f"{'wrote' if wrote else 'kept'} {a.generate}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
