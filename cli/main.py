"""The `vmnav` command line: the app, its command groups in the order `vmnav --help` lists them
(run.py, worlds.py, recordings.py, bench_commands.py, experiment.py), and the entry point.

Every deliberate error (`VmnavError`) is printed as one line on stderr with a non-zero exit;
heavy imports happen inside the commands so that `vmnav --help` stays fast.
"""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from vmnav.cli import loops, recordings, run, worlds
from vmnav.cli.bench_commands import bench_app
from vmnav.cli.common import (
    console,
)
from vmnav.cli.experiment import experiment_app
from vmnav.cli.rerun import rerun_app
from vmnav.shared import __version__
from vmnav.shared.errors import VmnavError

app = typer.Typer(
    name="vmnav",
    help="Planning under uncertainty for AUVs using virtual maps: run, record, replay.",
    no_args_is_help=True,
    rich_markup_mode="rich",
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
app.add_typer(bench_app, name="bench", rich_help_panel="Measure")
app.add_typer(experiment_app, name="experiment", rich_help_panel="Run")
app.add_typer(rerun_app)  # rerun, replan, vmap


def _version(value: bool) -> None:
    if value:
        print(f"vmnav {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Show the version and exit.")] = False,
) -> None:
    pass


app.command(rich_help_panel="Run")(run.demo)
app.command(rich_help_panel="Worlds")(worlds.worlds)
app.command("config", rich_help_panel="Worlds")(worlds.config_command)
app.command(rich_help_panel="Worlds")(worlds.services)
app.command(rich_help_panel="Run")(run.drive)
app.command(rich_help_panel="Run")(run.explore)
app.command(rich_help_panel="Run")(run.mission)


app.command(rich_help_panel="Recordings")(recordings.plot)
app.command(rich_help_panel="Recordings")(loops.loops)
app.command(rich_help_panel="Run")(run.service)
for _command in (recordings.inspect, recordings.digest, recordings.replay, recordings.recover,
                 recordings.record):
    app.command(rich_help_panel="Recordings")(_command)


def _short_helps(typer_app: typer.Typer) -> None:
    """The command lists of `vmnav --help` show each command's first docstring paragraph as one
    flowing line (the rich help keeps a docstring's hard line breaks there, and breaks them
    mid-sentence)."""
    import inspect as pyinspect

    for info in typer_app.registered_commands:
        doc = pyinspect.getdoc(info.callback) if info.callback else None
        if info.short_help is None and info.help is None and doc:
            info.short_help = " ".join(doc.split("\n\n")[0].split())
    for group in typer_app.registered_groups:
        if group.typer_instance is not None:
            _short_helps(group.typer_instance)


def main() -> None:
    _short_helps(app)
    from vmnav.cli.live import expand_foxglove_flag

    sys.argv = expand_foxglove_flag(sys.argv)
    try:
        app()
    except VmnavError as exc:
        from rich.markup import escape

        console.print(f"[red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        sys.exit(1)
    except KeyboardInterrupt:
        console.print("interrupted")
        sys.exit(130)
