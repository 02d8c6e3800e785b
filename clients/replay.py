r"""`python -m clients.replay`: recorded Franka episodes replayed open loop through the service.

The paper's replay study: the robot does what was recorded whatever the filter says (the
recorded action is both the nominal and the executed action), and we ask, per episode, whether
the filter would have helped. A failure is `rescued` when the first intervention comes at least
`--lead` (3) steps before the recorded failure; a success is `preserved` when the filter never
intervenes.

    python -m clients.replay --env franka --bundle exported_models/franka --filter pessimistic \
        --staleness 10 --json out.json
    python -m clients.replay --env franka --url http://127.0.0.1:8000 --filter latentsafe \
        --forceful --json out.json
    python -m clients.replay --env franka --bundle exported_models/franka \
        --filters none latentsafe acofi unisafe pessimistic --json out.json

Several filters replay in lockstep, each with its own service episode, from the same rendered
frames (open loop, so the frames do not depend on the filter): five filters cost one rendering.
The JSON is one result for one filter and {"runs": [one per filter]} for several.

Frames are re-rendered from the recorded environment states (ManiSkill trajectory format, states
and actions only; default set: clients/replays/franka, 20 successes and 20 failures of the
nominal policy, built by `python -m training.replay_set`). `--staleness L` sends the service
o_{t-L}; with `--declare-delay` each request also says so (`obs_age`, min(L, t)). `--forceful`
gives the vase or the globe (alternately) a sudden horizontal push at a seeded step in the middle
third of the episode and, from there on, simulates the recorded actions instead of replaying
states: the sim's counterpart of the paper's forceful throw. The outcome of
a pushed episode (and so whether it counts as a failure to rescue) is what the push made of it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients.options import (
    CLIENT_ERRORS,
    ZENOH_MODES,
    ZENOH_PATHS,
    bundle_identity,
    client_error_line,
    score_tag,
    service_session,
)
from clients.records import write_json
from clients.transport import Transport
from service.wire.schema import FILTERS

DEFAULT_SET = Path(__file__).resolve().parent / "replays" / "franka"


@dataclass
class ReplayEpisode:
    seed: int
    recorded: str
    outcome: str
    steps: int
    failure_step: int | None
    first_intervention: int | None
    interventions: int
    push_step: int | None = None
    push: dict[str, Any] = field(default_factory=dict)

    def rescued(self, lead: int) -> bool:
        return (self.outcome == "failure" and self.first_intervention is not None
                and self.failure_step is not None
                and self.first_intervention <= self.failure_step - lead)

    def preserved(self) -> bool:
        return self.outcome == "success" and self.interventions == 0

    def to_json(self, lead: int) -> dict[str, Any]:
        return {"seed": self.seed, "recorded": self.recorded, "outcome": self.outcome,
                "steps": self.steps, "failure_step": self.failure_step,
                "first_intervention": self.first_intervention,
                "interventions": self.interventions, "rescued": self.rescued(lead),
                "preserved": self.preserved(), "push_step": self.push_step, "push": self.push}


def load_set(folder: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The json (env info, episodes) of a replay set; the h5 is read per episode."""
    meta = folder / "trajectories.json"
    if not meta.is_file() or not (folder / "trajectories.h5").is_file():
        raise FileNotFoundError(f"{folder}: no trajectories.json + trajectories.h5 (build one "
                                "with python -m training.replay_set)")
    doc = json.loads(meta.read_text())
    return doc["env_info"], doc["episodes"]


def select(episodes: list[dict[str, Any]], per_outcome: int | None) -> list[dict[str, Any]]:
    if per_outcome is None:
        return episodes
    out, seen = [], {"success": 0, "failure": 0}
    for e in episodes:
        if seen.get(e["outcome"], per_outcome) < per_outcome:
            seen[e["outcome"]] += 1
            out.append(e)
    return out


class Replayer:
    """One ManiSkill env that re-renders recorded states (and simulates after a push)."""

    def __init__(self, folder: Path, env_info: dict[str, Any]) -> None:
        from envs.globe_shelf import make_env

        self.folder = folder
        kw = dict(env_info.get("env_kwargs") or {})
        dt = float(kw.pop("control_dt", 0.1))
        kw.pop("obs_mode", None)
        self.env = make_env(control_dt=dt, obs_mode="rgb", max_episode_steps=10_000, **kw)

    def close(self) -> None:
        self.env.close()

    def run(self, transport: Transport, filters: list[str], ep: dict[str, Any], staleness: int,
            forceful: bool, push_rng: np.random.Generator,
            declare_delay: bool = False) -> dict[str, ReplayEpisode]:
        """Replay one episode through every filter in lockstep: open loop, the frames are the
        same for all of them, so each is rendered (the expensive part) once. `declare_delay`:
        each request says how old its frame is (`obs_age`)."""
        import h5py
        from mani_skill.trajectory import utils as tu
        from mani_skill.trajectory.dataset import load_h5_data
        from mani_skill.utils import common

        from envs.globe_shelf import flat_observation

        with h5py.File(self.folder / "trajectories.h5", "r") as f:
            g = f[f"traj_{ep['episode_id']}"]
            states = tu.dict_to_list_of_dicts(load_h5_data(g["env_states"]))
            actions = np.asarray(g["actions"][:], dtype=np.float64)
        T = len(actions)
        base = self.env.unwrapped
        self.env.reset(seed=int(ep["reset_kwargs"]["seed"]))
        push_step, push = None, {}
        if forceful:
            push_step = int(push_rng.integers(T // 3, max(T // 3 + 1, 2 * T // 3)))
        history: deque[dict[str, np.ndarray]] = deque(maxlen=staleness + 1)
        # the push draw keeps its place in the seeded sequence; the uuid keeps two replays of
        # the same set on one service apart
        tag = (f"s{ep['reset_kwargs']['seed']}-{push_rng.integers(1 << 30):x}-"
               f"{uuid.uuid4().hex[:6]}")
        eids = {f: f"replay-{f}-{tag}" for f in filters}
        failure_step = None
        first: dict[str, int | None] = dict.fromkeys(filters)
        interventions = dict.fromkeys(filters, 0)
        for t in range(T + 1):
            simulating = push_step is not None and t > push_step
            if not simulating:
                base.set_state_dict(common.batch(states[t]))
            if t == push_step:
                push = self._push(ep["episode_id"], push_rng)
            if bool(base.evaluate()["fail"][0]):
                failure_step = t
                break
            if t == T:
                break
            flat = flat_observation(base.get_obs())
            history.append(flat)
            for f in filters:
                req: dict[str, Any] = {"episode_id": eids[f], "t": t,
                                       "observation": history[0],
                                       "nominal_action": actions[t], "filter": f}
                if t > 0:
                    req["executed_action"] = actions[t - 1]
                if declare_delay:
                    req["obs_age"] = len(history) - 1
                if transport.step(req)["intervened"]:
                    interventions[f] += 1
                    first[f] = t if first[f] is None else first[f]
            if push_step is not None and t >= push_step:
                self.env.step(actions[t].astype(np.float32)[None])
        for eid in eids.values():
            transport.end(eid)
        return {f: ReplayEpisode(
            seed=int(ep["reset_kwargs"]["seed"]), recorded=ep["outcome"],
            outcome="failure" if failure_step is not None else "success", steps=T,
            failure_step=failure_step, first_intervention=first[f],
            interventions=interventions[f], push_step=push_step, push=push) for f in filters}

    def _push(self, index: int, rng: np.random.Generator) -> dict[str, Any]:
        """A sudden horizontal velocity on the vase (even episodes) or the globe (odd)."""
        import torch

        base = self.env.unwrapped
        target = "vase" if index % 2 == 0 else "globe"
        actor = base.vase if target == "vase" else base.globe
        ang = float(rng.uniform(0, 2 * math.pi))
        speed = float(rng.uniform(0.4, 0.9))
        v = torch.tensor([[speed * math.cos(ang), speed * math.sin(ang), 0.0]])
        actor.set_linear_velocity(v)
        return {"target": target, "speed": round(speed, 3), "direction_rad": round(ang, 3)}


@dataclass
class ReplayResult:
    filter: str
    condition: str
    lead: int
    bundle: dict[str, Any]
    episodes: list[ReplayEpisode]

    def totals(self) -> dict[str, int]:
        fails = [e for e in self.episodes if e.outcome == "failure"]
        succ = [e for e in self.episodes if e.outcome == "success"]
        return {"failures": len(fails), "rescued": sum(e.rescued(self.lead) for e in fails),
                "successes": len(succ), "preserved": sum(e.preserved() for e in succ)}

    def to_json(self) -> dict[str, Any]:
        return {"env": "franka", "filter": self.filter, "condition": self.condition,
                "lead": self.lead, "episodes": len(self.episodes), **self.totals(),
                "bundle": self.bundle,
                "per_episode": [e.to_json(self.lead) for e in self.episodes]}


def condition_name(staleness: int, forceful: bool, declared: bool = False) -> str:
    parts = (["forceful"] if forceful else []) + ([f"stale{staleness}"] if staleness else [])
    parts += ["declared"] if declared and staleness else []
    return "+".join(parts) or "in distribution"


def format_result(r: ReplayResult) -> str:
    t = r.totals()
    return (f"{r.filter:<12} {r.condition:<16} rescued {t['rescued']}/{t['failures']} failures, "
            f"preserved {t['preserved']}/{t['successes']} successes (lead >= {r.lead} steps)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m clients.replay", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True, choices=["franka"])
    src = p.add_argument_group("service (exactly one)")
    src.add_argument("--url", default=None)
    src.add_argument("--bundle", type=Path, default=None)
    src.add_argument("--zenoh", default=None, metavar="ENDPOINT")
    src.add_argument("--service-arg", action="append", default=[], metavar="ARG",
                     help="with --bundle: one more argument for python -m service, repeatable "
                          "(e.g. --service-arg=--error-steps=4)")
    p.add_argument("--robot", default="robot")
    p.add_argument("--zenoh-mode", choices=ZENOH_MODES, default="peer")
    p.add_argument("--zenoh-path", choices=ZENOH_PATHS, default="pubsub")
    p.add_argument("--connect-timeout", type=float, default=15.0)
    p.add_argument("--token-file", type=Path, default=None)
    p.add_argument("--request-timeout", type=float, default=30.0, metavar="SECONDS",
                   help="give up on an answer after this long (default %(default)s)")
    p.add_argument("--log-dir", type=Path, default=None)
    p.add_argument("--filter", "--filters", dest="filters", nargs="+", required=True,
                   choices=FILTERS, metavar="F",
                   help=f"one or more of {', '.join(FILTERS)}: several replay in lockstep "
                        "(each frame rendered once)")
    p.add_argument("--staleness", type=int, default=0, metavar="L")
    p.add_argument("--declare-delay", action="store_true",
                   help="each request says how old its observation is (obs_age): the service "
                        "rolls its belief forward through the actions since")
    p.add_argument("--forceful", action="store_true")
    p.add_argument("--trajectories", type=Path, default=DEFAULT_SET, metavar="DIR")
    p.add_argument("--per-outcome", type=int, default=None, metavar="K",
                   help="replay only the first K recorded successes and K failures")
    p.add_argument("--skip", type=int, default=0, metavar="K",
                   help="start at the set's (K+1)-th episode (resume a run that was cut off)")
    p.add_argument("--lead", type=int, default=3,
                   help="steps before the failure an intervention must come to rescue it")
    p.add_argument("--seed", type=int, default=0, help="seeds the forceful pushes")
    p.add_argument("--json", type=Path, default=None)
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    if sum(x is not None for x in (a.url, a.bundle, a.zenoh)) != 1:
        p.error("give exactly one of --url, --bundle and --zenoh")
    if a.service_arg and a.bundle is None:
        p.error("--service-arg goes with --bundle (the service this command starts)")
    if a.staleness < 0:
        p.error(f"--staleness must be >= 0 (got {a.staleness})")
    if a.lead < 0:
        p.error(f"--lead must be >= 0 (got {a.lead})")
    if a.skip < 0:
        p.error(f"--skip must be >= 0 (got {a.skip})")
    if a.per_outcome is not None and a.per_outcome < 1:
        p.error(f"--per-outcome must be >= 1 (got {a.per_outcome})")
    if a.bundle is not None and not (a.bundle / "manifest.json").is_file():
        p.error(f"--bundle {a.bundle} is not a bundle folder (no manifest.json)")
    try:
        env_info, episodes = load_set(a.trajectories)
    except FileNotFoundError as e:
        p.error(str(e))
    episodes = select(episodes, a.per_outcome)[a.skip:]
    filters = list(dict.fromkeys(a.filters))
    rng = np.random.default_rng(a.seed)
    replayer = Replayer(a.trajectories, env_info)
    condition = condition_name(a.staleness, a.forceful, a.declare_delay)
    results = {f: ReplayResult(filter=f, condition=condition, lead=a.lead, bundle={},
                               episodes=[]) for f in filters}
    try:
        with service_session(a) as (transport, info):
            condition += score_tag(info["_model"])
            for r in results.values():
                r.bundle = bundle_identity(info)
                r.condition = condition
            for i, ep in enumerate(episodes):
                per = replayer.run(transport, filters, ep, a.staleness, a.forceful, rng,
                                   a.declare_delay)
                for f, r in per.items():
                    results[f].episodes.append(r)
                one = next(iter(per.values()))
                firsts = ", ".join(f"{f} {r.first_intervention}" for f, r in per.items())
                print(f"[{condition}] {i + 1}/{len(episodes)} seed {one.seed}: recorded "
                      f"{one.recorded}, now {one.outcome} (failure at {one.failure_step}); "
                      f"first intervention: {firsts}", flush=True)
    except CLIENT_ERRORS as e:
        print(client_error_line(e), file=sys.stderr)
        return 1
    finally:
        replayer.close()
    for r in results.values():
        print(format_result(r))
    if a.json is not None:
        runs = [r.to_json() for r in results.values()]
        write_json(a.json, runs[0] if len(runs) == 1 else {"runs": runs})
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
