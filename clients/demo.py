"""`python -m clients.demo`: the closed-loop demo, from nothing but the committed bundles.

Default: the service on exported_models/dubins and a short Dubins study (every filter, without
and with the slippery zone, same seeds): the outcome table and the rollout figure go to
runs/demo/. `--env toy` instead drives the analytic toy bundle and prints every decision.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from clients.http import HttpClient
from clients.launch import ServiceProcess
from envs.toy import ToyConfig, ToyPoint


def run_toy_episode(
    client: HttpClient,
    filter: str,
    episode_id: str,
    drift: tuple[float, float] = (0.0, 0.0),
    out=sys.stdout,
) -> str:
    """One episode of the toy point; `drift` is an unmodelled push the bundle does not know."""
    env = ToyPoint(ToyConfig(drift=drift))
    obs = env.reset()
    print(f"\nepisode {episode_id}: filter {filter}, unmodelled drift {drift}", file=out)
    print(f"{'t':>3} {'x':>6} {'y':>6}  {'source':<7} {'e_t':>7} {'radius':>6} {'V':>7} "
          f"{'V_bar':>7}  action", file=out)
    outcome = None
    t = 0
    while outcome is None:
        r = client.step(episode_id, t, obs, env.nominal_action(), filter=filter)
        d = r["diagnostics"]
        e = "-" if d["prediction_error"] is None else f"{d['prediction_error']:.4f}"
        vb = "-" if d["pessimistic_value"] is None else f"{d['pessimistic_value']:+.3f}"
        a = np.asarray(r["action"])
        print(f"{t:>3} {env.state[0]:+6.2f} {env.state[1]:+6.2f}  {r['source']:<7} {e:>7} "
              f"{d['radius']:6.3f} {d['value']:+7.3f} {vb:>7}  [{a[0]:+.2f} {a[1]:+.2f}]",
              file=out)
        obs, outcome = env.step(a)
        t += 1
    summary = client.end(episode_id)
    print(f"outcome: {outcome} after {t} steps, {summary['interventions']} interventions, "
          f"miscoverage {summary['miscoverage']}", file=out)
    return outcome


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clients.demo", description=__doc__)
    p.add_argument("--env", choices=["dubins", "toy"], default="dubins")
    p.add_argument("--bundle", type=Path, default=None,
                   help="default: exported_models/<env>")
    p.add_argument("--episodes", type=int, default=10, help="dubins: episodes per filter and world")
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="dubins: table and figure")
    p.add_argument("--url", default=None, help="use a running service instead of starting one")
    p.add_argument("--filters", nargs="+", default=None,
                   help="default: dubins, every filter the bundle supports; toy: none "
                        "latentsafe pessimistic")
    p.add_argument("--drift", nargs=2, type=float, default=[0.02, -0.02], metavar=("DX", "DY"),
                   help="the shifted world's unmodelled drift per step (the model's is 0)")
    a = p.parse_args(argv)
    a.bundle = a.bundle or Path("exported_models") / a.env
    if a.env == "dubins":
        from clients import study

        where = ["--url", a.url] if a.url else ["--bundle", str(a.bundle)]
        chosen = ["--filters", *a.filters] if a.filters else []
        return study.main(["--env", "dubins", *where, "--episodes", str(a.episodes),
                           "--out", str(a.out), "--quiet", *chosen])
    if a.url is None and not (a.bundle / "manifest.json").is_file():
        p.error(f"{a.bundle} is not a bundle folder (no manifest.json)")
    outcomes = {}
    with tempfile.TemporaryDirectory() as logs:
        svc = None if a.url else ServiceProcess(a.bundle, log_dir=logs).start()
        try:
            with HttpClient(a.url or svc.url) as client:
                info = client.model()
                print(f"service: bundle {info['name']} {info['version']}")
                for world, drift in (("model right", (0.0, 0.0)), ("model wrong", tuple(a.drift))):
                    for f in a.filters or ["none", "latentsafe", "pessimistic"]:
                        eid = f"demo-{f}-{'shift' if any(drift) else 'nominal'}"
                        outcomes[(world, f)] = run_toy_episode(client, f, eid, drift)
        finally:
            if svc:
                svc.stop()
    print(f"\n{'world':<12} {'filter':<12} outcome")
    for (world, f), o in outcomes.items():
        print(f"{world:<12} {f:<12} {o}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
