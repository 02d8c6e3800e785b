r"""`python -m clients.imagine`: what the filter imagined when it intervened (the paper's Fig. 4).

Drives one episode (pessimistic by default) through the service and, at the first intervention,
asks `GET /episodes/{id}/imagination` for the decoded nominal imagination (feat' after the
nominal action) and the worst point of the ball PGD found; the figure sets them beside what the
camera really saw one step later.

    python -m clients.imagine --env franka --bundle exported_models/franka --seed 3 --dt 0.2 \
        --out docs/results/franka_imagination.png
    python -m clients.imagine --env dubins --bundle exported_models/dubins --seed 2 \
        --slip-factor 1.5 --out docs/results/dubins_imagination.png
"""

from __future__ import annotations

import argparse
import sys
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from clients.adapters import ADAPTERS, close_adapter, make_adapter
from clients.http import HttpClient
from clients.launch import ServiceProcess
from clients.options import CLIENT_ERRORS, DriveError, client_error_line
from service.wire.schema import FILTERS, decode_array


def drive_until_intervention(http: HttpClient, adapter: Any, filter: str, seed: int,
                             max_steps: int) -> dict[str, Any] | None:
    """Step until the first intervention; returns the imagination, the observation then and the
    observation after the safety action (None if the episode ends without one)."""
    eid = f"imagine-{uuid.uuid4().hex[:8]}"
    cur = adapter.reset(seed)
    try:
        for t in range(max_steps):
            if cur.outcome is not None:
                return None
            obs = adapter.observation(cur.obs)
            r = http.step(eid, t, obs, adapter.nominal(cur.state), filter=filter)
            if r["intervened"]:
                imag = http.imagination(eid)
                nxt = adapter.step(np.asarray(r["action"]))
                return {"t": t, "imagination": imag, "seen": obs, "next": nxt.obs,
                        "diagnostics": r["diagnostics"], "outcome_state": nxt.state.tolist()}
            cur = adapter.step(np.asarray(r["action"]))
        return None
    finally:
        http.end(eid)


def plot_imagination(found: dict[str, Any], path: Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    imag = found["imagination"]
    names = list(imag["nominal"])
    cols = ["seen at t", "next frame (safety action)", "nominal imagination", "worst case"]
    fig, axes = plt.subplots(len(names), 4, figsize=(10, 2.7 * len(names)), squeeze=False,
                             layout="constrained")
    for i, n in enumerate(names):
        pics = [found["seen"][n], found["next"][n], decode_array(imag["nominal"][n], n),
                decode_array(imag["worst"][n], n) if imag["worst"] else None]
        for j, (ax, pic) in enumerate(zip(axes[i], pics, strict=True)):
            ax.set_xticks([])
            ax.set_yticks([])
            if pic is None:
                ax.text(0.5, 0.5, "(no ball: not pessimistic)", ha="center", va="center")
            else:
                ax.imshow(np.asarray(pic, dtype=np.uint8), interpolation="nearest")
            if i == 0:
                ax.set_title(cols[j], fontsize=9)
            if j == 0:
                ax.set_ylabel(n, fontsize=9)
    d = found["diagnostics"]
    pv = d.get("pessimistic_value")
    fig.suptitle((title + "\n" if title else "") + f"first intervention at t = {found['t']}: "
                 f"e_t {d.get('prediction_error') or 0:.3f}, radius {d['radius']:.3f}, "
                 f"V {d['value']:.3f}" + (f", V_bar {pv:.3f}" if pv is not None else ""),
                 fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m clients.imagine", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True, choices=sorted(ADAPTERS))
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--url", default=None)
    src.add_argument("--bundle", type=Path, default=None)
    p.add_argument("--filter", choices=FILTERS, default="pessimistic")
    p.add_argument("--seed", type=int, default=0, help="first seed to try")
    p.add_argument("--tries", type=int, default=10,
                   help="seeds to try until one has an intervention")
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--dt", type=float, default=None, help="franka: control period")
    p.add_argument("--staleness", type=int, default=None, help="franka: observation lag")
    p.add_argument("--slip-factor", type=float, default=None, help="dubins: zone factor")
    p.add_argument("--out", type=Path, required=True)
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    if a.bundle is not None and not (a.bundle / "manifest.json").is_file():
        p.error(f"--bundle {a.bundle} is not a bundle folder (no manifest.json)")
    if a.tries < 1:
        p.error("--tries must be >= 1")
    if a.env == "franka":
        kw: dict[str, Any] = {"control_dt": a.dt or 0.1, "staleness": a.staleness or 0}
    else:
        kw = {"slip_factor": a.slip_factor}
    adapter = make_adapter(a.env, **kw)
    svc = None
    try:
        if a.bundle is not None:
            svc = ServiceProcess(a.bundle)
            svc.start()
        url = svc.url if svc is not None else a.url
        with HttpClient(url, timeout=30.0, packed_arrays=True) as http:
            for seed in range(a.seed, a.seed + a.tries):
                found = drive_until_intervention(http, adapter, a.filter, seed, a.max_steps)
                if found is not None:
                    path = plot_imagination(found, a.out, f"{a.env} {adapter.condition()}, "
                                                          f"{a.filter}, seed {seed}")
                    print(f"wrote {path} (seed {seed}, t = {found['t']})")
                    return 0
        raise DriveError(f"no intervention in seeds {a.seed}..{a.seed + a.tries - 1}")
    except (*CLIENT_ERRORS, RuntimeError, TimeoutError) as e:
        print(client_error_line(e), file=sys.stderr)
        return 1
    finally:
        if svc is not None:
            svc.stop()
        close_adapter(adapter)


if __name__ == "__main__":
    sys.exit(main())
