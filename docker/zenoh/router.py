"""A zenoh router for the compose stack where the eclipse/zenoh image cannot be pulled: the same
zenoh runtime from eclipse-zenoh's Python wheel, opened in router mode on the compose file's
docker/zenoh/router.json5. The wheel loads no plugins, so in place of zenohd's REST plugin it
answers the stack's healthcheck (GET /@/*/router on 8000) and nothing else.

    docker build -f docker/Dockerfile.zenoh -t skeptic-zenoh:local .
    ZENOH_IMAGE=skeptic-zenoh:local docker-compose up ...
"""

from __future__ import annotations

import argparse
import http.server
import sys
from collections.abc import Sequence

import zenoh


class Health(http.server.BaseHTTPRequestHandler):
    """200 on the router's admin path while the session is open (it lives as long as we do)."""

    def do_GET(self) -> None:
        ok = self.path.startswith("/@/") and self.path.endswith("/router")
        self.send_response(200 if ok else 404)
        self.send_header("Content-Type", "application/json")
        self.end_headers()
        self.wfile.write(b"[]" if ok else b"")

    def log_message(self, format: str, *args: object) -> None:
        """Quiet: the healthcheck polls every few seconds."""


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-c", "--config", default="/etc/zenoh/router.json5",
                   help="zenohd's configuration (mode router, listen endpoints, scouting)")
    p.add_argument("--health-port", type=int, default=8000)
    a = p.parse_args(argv)
    session = zenoh.open(zenoh.Config.from_file(a.config))
    print(f"zenoh router {session.zid()} listening ({a.config}); health on :{a.health_port}",
          flush=True)
    try:
        http.server.ThreadingHTTPServer(("0.0.0.0", a.health_port), Health).serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
