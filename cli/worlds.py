"""The worlds and config commands: what a run starts from."""

from __future__ import annotations

from typing import Annotated

import typer
from rich import box
from rich.table import Table

from vmnav.cli.common import ConfigOpt, dflt, out, print_json


def worlds(
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """The built-in environments: size, start and goals, in the map frame (ENU: x east, y north;
    yaw counter-clockwise from +x, so 0 deg faces east and 90 deg north)."""
    from vmnav.shared.world import builtin_worlds, load_world

    rows = []
    for name in builtin_worlds():
        w = load_world(name)
        rows.append({"name": name, "size_m": list(w.size_m),
                     "start": [w.start.x_m, w.start.y_m, w.start.yaw_deg],
                     "goals": [list(g) for g in w.goals], "structures": len(w.structures),
                     "explore_m": round(w.explore_length_m, 1),
                     "tradeoff": w.tradeoff.model_dump() if w.tradeoff else None,
                     "description": w.description})
    if json_out:
        print_json(rows)
        return
    table = Table(box=box.SIMPLE_HEAD, caption="map frame ENU, metres (rounded here; --json: "
                  "exact): x east, y north; yaw "
                  "counter-clockwise from +x (east); compass heading = (90 - yaw) mod 360",
                  caption_justify="left")
    for head in ("world", "size (m)", "start (m)", "yaw (deg)", "goals (m)", "parts"):
        table.add_column(head, no_wrap=True)
    for r in rows:
        table.add_row(r["name"], "{:g} x {:g}".format(*r["size_m"]),
                      "({:.0f}, {:.0f})".format(*r["start"][:2]), f"{r['start'][2]:.0f}",
                      "\n".join(f"{i}: ({g[0]:.0f}, {g[1]:.0f})"
                                for i, g in enumerate(r["goals"], start=1)),
                      str(r["structures"]))
    out.print(table)


def config_command(
    key: Annotated[str | None, typer.Argument(help="a section (planner) or one key "
                                              "(planner.alpha_per_m)" + dflt("everything"))]
    = None,
    config: ConfigOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON (with each value's "
                                           "description)")] = False,
) -> None:
    """The resolved configuration a run starts from: every value with its unit and where it
    came from (default, the --config file, or a VMNAV_* environment variable); a run command's
    own flags (--seed, --max-sim-time, ...) override these."""
    from vmnav.cli.config_cmd import config_rows, show
    from vmnav.shared.errors import ConfigError

    rows = config_rows(config, key)
    if not rows:
        raise ConfigError(f"no config section or key {key!r}; see vmnav config")
    if json_out:
        print_json(rows)
        return
    heads = ("key", "value", "unit", "source") + (("description",) if out.width >= 140 else ())
    table = Table(box=box.SIMPLE_HEAD)
    for head in heads:
        table.add_column(head, overflow="fold")
    for r in rows:
        table.add_row(*(show(r["value"]) if h == "value" else r[h] for h in heads))
    out.print(table)


def services(
    json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """The services a run is built from and the planner strategies, built in and installed
    (entry points vmnav.services, vmnav.strategies): the names --swap NAME=... and --planner
    take."""
    from vmnav.services.planner.strategies import STRATEGIES
    from vmnav.shared.plugins import SERVICES_GROUP, STRATEGIES_GROUP, installed, package_of
    from vmnav.shared.wiring import CLOCK_MASTER_PHASE, SERVICES

    def role(spec) -> str:  # type: ignore[no-untyped-def]
        return ("clock master" if spec.phase == CLOCK_MASTER_PHASE else
                "sink" if spec.sink else "worker")

    def plugins(group: str) -> list[dict[str, str]]:
        return [{"name": n, "factory": ep.value, "package": package_of(ep)}
                for n, ep in sorted(installed(group).items())]

    data = {
        "services": [{"name": s.name, "factory": s.factory, "role": role(s)}
                     for s in SERVICES.values()],
        "installed_services": plugins(SERVICES_GROUP),
        "strategies": list(STRATEGIES),
        "installed_strategies": plugins(STRATEGIES_GROUP),
    }
    if json_out:
        print_json(data)
        return
    table = Table(box=box.SIMPLE_HEAD, title="services (--swap NAME=module:factory or "
                  "NAME=PLUGIN)", title_justify="left")
    for head in ("name", "factory", "role / package"):
        table.add_column(head, overflow="fold", no_wrap=head != "role / package")
    for s in data["services"]:
        table.add_row(s["name"], s["factory"], s["role"])
    for p in data["installed_services"]:
        table.add_row(p["name"], p["factory"], f"plugin: {p['package']}")
    out.print(table)
    table = Table(box=box.SIMPLE_HEAD, title="planner strategies (--planner NAME)",
                  title_justify="left")
    for head in ("name", "factory", "from"):
        table.add_column(head, overflow="fold", no_wrap=head != "from")
    for name in data["strategies"]:
        table.add_row(name, "vmnav.services.planner.strategies:make_strategy", "built in")
    for p in data["installed_strategies"]:
        table.add_row(p["name"], p["factory"], f"plugin: {p['package']}")
    out.print(table)
