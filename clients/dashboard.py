"""The fleet's Grafana dashboard, generated from code (grafana-foundation-sdk) so that every panel's
query is one reviewed line here, and the queries can be checked against a real Prometheus
(tests/test_operator_views.py evaluates each of them on a live worker).

    python -m clients.dashboard --out docker/grafana/dashboards/skeptic.json
    python -m clients.dashboard --check docker/grafana/dashboards/skeptic.json

Sources: the workers' /metrics (service/ops/metrics.py; never labelled by episode, so per-worker and
per-filter only) and each robot's own `skeptic_robot_*{robot}` (clients/robot_metrics.py), which
is where per-robot interventions, e_t and deadline misses live.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DATASOURCE_UID = "skeptic-prometheus"
"""The uid docker/grafana/provisioning/datasources/prometheus.yml gives Prometheus."""
DASHBOARD_UID = "skeptic-fleet"


@dataclass(frozen=True)
class Query:
    expr: str
    legend: str = ""


@dataclass(frozen=True)
class PanelSpec:
    """One panel: what it shows and how (timeseries, stat or table), width in grid units."""

    title: str
    kind: str
    queries: tuple[Query, ...]
    unit: str = ""
    width: int = 8
    description: str = ""
    mappings: dict[str, str] = field(default_factory=dict)
    """Stat panels: value -> text (e.g. 1 -> weak)."""


def _q(le: str, by: str) -> str:
    return (f"histogram_quantile({le}, sum by (le, {by}) "
            f"(rate(skeptic_step_latency_seconds_bucket[1m])))")


PANELS: tuple[PanelSpec, ...] = (
    PanelSpec("Steps a second", "timeseries",
              (Query("sum by (instance) (rate(skeptic_steps_total[1m]))", "{{instance}}"),),
              unit="reqps", description="Answered steps, per worker"),
    PanelSpec("Latency from arrival, p50 and p99", "timeseries",
              (Query(_q("0.5", "instance"), "p50 {{instance}}"),
               Query(_q("0.99", "instance"), "p99 {{instance}}")),
              unit="s", description="Arrival to answer, queue included (15 Hz budget 66.7 ms)"),
    PanelSpec("Refusals by cause", "timeseries",
              (Query("sum by (cause) (rate(skeptic_refusals_total[1m]))", "{{cause}}"),),
              unit="reqps", description="Steps refused before any work (admission, queues)"),
    PanelSpec("Deadline misses per robot", "timeseries",
              (Query("sum by (robot) (increase(skeptic_robot_deadline_misses_total[1m]))",
                     "{{robot}}"),),
              description="Answers later than the control period: the robot's fallback ran"),
    PanelSpec("Interventions per robot", "timeseries",
              (Query("sum by (robot) (rate(skeptic_robot_interventions_total[1m]))",
                     "{{robot}}"),
               Query("sum by (filter) (rate(skeptic_interventions_total[1m]))",
                     "service, {{filter}}")),
              unit="reqps", description="Safety actions returned"),
    PanelSpec("e_t and ACI radius per robot", "timeseries",
              (Query("skeptic_robot_prediction_error", "e_t {{robot}}"),
               Query("skeptic_robot_radius", "radius {{robot}}")),
              description="The last step's latent prediction error and uncertainty radius"),
    PanelSpec("Shards per worker", "timeseries",
              (Query("skeptic_fleet_shards", "{{instance}}"),
               Query("max(skeptic_fleet_members)", "live workers")),
              description="Which worker holds how many shards (rendezvous hashing)"),
    PanelSpec("Shard owners", "table",
              (Query("max by (shard, instance) (skeptic_fleet_shard_owned == 1)"),),
              width=12, description="The worker serving each shard, from each worker's "
              "skeptic_fleet_shard_owned{shard} (1: served here)"),
    PanelSpec("Shards not owned exactly once", "stat",
              (Query("count(sum by (shard) (skeptic_fleet_shard_owned) != 1) or vector(0)",
                     "shards"),),
              width=4, mappings={"0": "none"},
              description="Shards no live worker serves, or two do; 0 in a settled fleet"),
    PanelSpec("Queue and live episodes", "timeseries",
              (Query("skeptic_queue_depth", "queue {{instance}}"),
               Query("skeptic_episodes_live", "episodes {{instance}}")),
              description="Admitted steps not yet answered; episodes held in memory"),
    PanelSpec("Bundle weak?", "stat", (Query("max(skeptic_bundle_weak)", "weak"),),
              width=4, mappings={"0": "usable", "1": "WEAK"},
              description="1 when any worker serves a bundle whose held-out verdict is weak"),
    PanelSpec("Bundle in use", "table",
              (Query("max by (instance, name, version, quality) (skeptic_bundle_info)"),),
              width=12, description="skeptic_bundle_info{name, version, quality} per worker"),
)


def queries() -> list[str]:
    """Every PromQL expression the dashboard runs."""
    return [q.expr for p in PANELS for q in p.queries]


def _panel(spec: PanelSpec) -> Any:
    from grafana_foundation_sdk.builders import prometheus, stat, table, timeseries
    from grafana_foundation_sdk.models import dashboard as dm

    kinds = {"timeseries": timeseries.Panel, "stat": stat.Panel, "table": table.Panel}
    panel = (kinds[spec.kind]().title(spec.title).description(spec.description)
             .datasource(dm.DataSourceRef(type_val="prometheus", uid=DATASOURCE_UID))
             .span(spec.width).height(8))
    if spec.unit:
        panel = panel.unit(spec.unit)
    for i, q in enumerate(spec.queries):
        target = prometheus.Dataquery().expr(q.expr).ref_id(chr(ord("A") + i))
        if q.legend:
            target = target.legend_format(q.legend)
        if spec.kind == "table":
            target = target.instant().format(dm_format())
        panel = panel.with_target(target)
    if spec.mappings:
        panel = panel.mappings([dm.ValueMap(options={
            k: dm.ValueMappingResult(text=v, color="red" if k != "0" else "green")
            for k, v in spec.mappings.items()})])
    return panel


def dm_format() -> Any:
    from grafana_foundation_sdk.models import prometheus as pm

    return pm.PromQueryFormat.TABLE


def build() -> dict[str, Any]:
    """The dashboard as the JSON Grafana's file provisioning reads."""
    from grafana_foundation_sdk.builders.dashboard import Dashboard
    from grafana_foundation_sdk.cog.encoder import JSONEncoder

    d = (Dashboard("Skeptic fleet").uid(DASHBOARD_UID).tags(["skeptic"]).refresh("5s")
         .time("now-15m", "now").timezone("browser").editable())
    for spec in PANELS:
        d = d.with_panel(_panel(spec))
    return json.loads(JSONEncoder(sort_keys=True, indent=2).encode(d.build()))


def render() -> str:
    return json.dumps(build(), indent=2, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clients.dashboard", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--out", type=Path, help="write the dashboard JSON here")
    g.add_argument("--check", type=Path, help="exit 1 if this file is not what the code makes")
    g.add_argument("--queries", action="store_true", help="print every PromQL query")
    a = p.parse_args(argv)
    if a.queries:
        print("\n".join(queries()))
        return 0
    text = render()
    if a.check is not None:
        if not a.check.is_file() or a.check.read_text() != text:
            print(f"{a.check} is stale: python -m clients.dashboard --out {a.check}",
                  file=sys.stderr)
            return 1
        return 0
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text)
    print(f"wrote {a.out} ({len(PANELS)} panels)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
