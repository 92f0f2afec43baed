"""`vmnav loops`: the loop audit of a SLAM recording (shared/loop_audit.py)."""

from __future__ import annotations

from typing import Annotated

import typer
from rich import box
from rich.table import Table

from vmnav.cli.common import FileArg, console, out, print_json


def loops(
    file: FileArg,
    top: Annotated[int, typer.Option(min=0, help="rows to list, worst first (0: all)")] = 15,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON: the summary and "
                                           "every loop")] = False,
    allow_truncated: Annotated[bool, typer.Option(help="audit the readable part of a file "
                                                  "cut short instead of failing")] = False,
    why: Annotated[bool, typer.Option("--why", help="also re-run SLAM on the recording and "
                                      "count how every candidate's verification ended (the "
                                      "test it failed, or verified), per stretch of 50 "
                                      "keyframes: why a revisit closed no loop (minutes on "
                                      "an exploration)")] = False,
) -> None:
    """Audit the accepted loop closures of a SLAM recording against its truth: each loop's
    error along what it measures (m and its own sigmas), its heading error, dead reckoning's
    relative heading error it was pulled toward, and the same match redone on true poses (the
    sonar's own floor)."""
    from vmnav.shared.loop_audit import audit

    with console.status(f"auditing the loops of {file} (re-matching each on true poses)"):
        result = audit(file, allow_truncated=allow_truncated)
    checks = _verifications(file) if why else None
    if json_out:
        data = result.to_json()
        if checks is not None:
            data["verifications"] = _why_json(checks)
        print_json(data)
        return
    s = result.summary()
    if result.prior is not None:
        left = (f"; {result.unaudited} to the prior's keyframes are left out: {result.prior} "
                "is not at hand or holds no truth" if result.unaudited else "")
        out.print(f"{file} is a mission on {result.prior}: its {result.prior_loops} loops of "
                  f"the prior itself are not audited here (`vmnav loops` on the exploration "
                  f"does){left}", highlight=False)
    if result.views is not None:
        v = result.views
        out.print(f"  of its {v.keyframes} keyframes, {v.near} passed within {v.radius_m:g} m "
                  f"of a prior keyframe, {v.in_heading} of one within {v.max_heading_deg:g} deg "
                  "of their heading: only those can be loop candidates (final estimates)",
                  highlight=False)
    if not s["loops"]:
        out.print(f"{file}: no accepted loop closure to audit")
        if checks is not None:  # what --why is for: why no revisit closed a loop
            _print_why(checks)
        return
    out.print(
        f"{file}: {s['loops']} loops ({s['one_direction']} measure one direction only), "
        f"{s['over_1m']} more than 1 m off; error median {s['error_median_m']:.2f} m, p90 "
        f"{s['error_p90_m']:.2f}, max {s['error_max_m']:.2f}, rms z {s['error_z_rms']:.1f}; "
        f"heading rms {s['heading_rms_deg']:.2f} deg (z {s['heading_z_rms']:.1f})", highlight=False)
    out.print(
        f"  on true poses (the sonar's floor): {s['floor_over_1m']} more than 1 m off; median "
        f"{s['floor_median_m']:.2f} m, p90 {s['floor_p90_m']:.2f}, max {s['floor_max_m']:.2f}; "
        f"heading rms {s['floor_heading_rms_deg']:.2f} deg; matched structure "
        f"{s['range_median_m']:.1f} m away (median)", highlight=False)
    rows = sorted(result.rows, key=lambda r: -r.error_m)
    table = Table(box=box.SIMPLE_HEAD, pad_edge=False)
    for head in ("old", "new", "dims", "error m", "z", "heading deg", "z", "DR deg",
                 "floor m", "floor deg", "range m"):
        table.add_column(head, justify="right")
    for r in rows[:top] if top else rows:
        table.add_row(str(r.old_key), str(r.new_key), str(r.dims), f"{r.error_m:.2f}",
                      f"{r.error_z:.1f}", f"{r.heading_error_deg:+.2f}", f"{r.heading_z:+.1f}",
                      f"{r.prior_heading_error_deg:+.2f}", f"{r.floor_error_m:.2f}",
                      f"{r.floor_heading_error_deg:+.2f}", f"{r.range_m:.1f}")
    out.print(table)
    if checks is not None:
        _print_why(checks)


def _verifications(file):  # type: ignore[no-untyped-def]
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from vmnav.shared.loop_audit import verifications

    with Progress(TextColumn("re-running SLAM on the recording"), BarColumn(),
                  TextColumn("{task.percentage:>3.0f}%"), TimeRemainingColumn(),
                  console=console, transient=True) as progress:
        task = progress.add_task("slam", total=None)

        def on_tick(k: int, ticks: int) -> None:
            if k % 200 == 0 or k + 1 == ticks:
                progress.update(task, completed=k + 1, total=ticks)

        return verifications(file, on_tick)


def _why_json(rows):  # type: ignore[no-untyped-def]
    from collections import Counter

    from vmnav.shared.loop_audit import stretches

    return {"outcomes": dict(Counter(r.outcome for r in rows)),
            "stretches": [{"first_key": a, "last_key": b, "x_m": round(x, 1),
                           "y_m": round(y, 1), "outcomes": dict(c)}
                          for a, b, x, y, c in stretches(rows)]}


def _print_why(rows) -> None:  # type: ignore[no-untyped-def]
    from collections import Counter

    from vmnav.shared.loop_audit import stretches

    total = Counter(r.outcome for r in rows)
    out.print(f"{len(rows)} loop candidates verified: " + ", ".join(
        f"{n} {o}" for o, n in total.most_common()), highlight=False)
    for a, b, x, y, counts in stretches(rows):
        out.print(f"  keyframes {a}-{b} near ({x:.0f}, {y:.0f}) m: " + ", ".join(
            f"{n} {o}" for o, n in counts.most_common()), highlight=False)
