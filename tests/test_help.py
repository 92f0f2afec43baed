"""The help a new user reads: every option that has a default shows it."""

from __future__ import annotations

import pytest
import typer
from typer.core import TyperGroup, TyperOption
from typer.testing import CliRunner

from vmnav.cli.main import app


def _commands(group: TyperGroup, path: tuple[str, ...] = ()):
    for name, cmd in group.commands.items():
        if isinstance(cmd, TyperGroup):
            yield from _commands(cmd, (*path, name))
        else:
            yield (*path, name), cmd


COMMANDS = sorted(_commands(typer.main.get_command(app)), key=lambda c: c[0])


def _help(path: tuple[str, ...], width: int = 1000) -> str:
    # by default wide enough that no help line wraps: each option's row is one line
    result = CliRunner().invoke(app, [*path, "--help"], env={"TERMINAL_WIDTH": str(width),
                                                            "COLUMNS": str(width)})
    assert result.exit_code == 0, result.output
    return result.output


def _needs_a_default(param) -> bool:
    if not isinstance(param, TyperOption) or param.required or param.name == "help":
        return False
    if param.hidden or param.is_eager:
        return False
    # a plain flag (--json, --force) has no value to show: it is off unless given
    return not (param.is_flag and not param.secondary_opts)


@pytest.mark.parametrize("path,command", COMMANDS, ids=[" ".join(c[0]) for c in COMMANDS])
def test_every_option_with_a_default_shows_it(path, command):
    text = _help(path)
    rows = [line.strip(" │") for line in text.splitlines()]
    missing = []
    for param in command.params:
        if not _needs_a_default(param):
            continue
        name = max(param.opts, key=len)
        row = next((r for r in rows if r.startswith(param.opts[0])), None)
        assert row is not None, f"{name} is not in the help of vmnav {' '.join(path)}"
        if "[default: " not in row:
            missing.append(name)
    assert not missing, f"vmnav {' '.join(path)}: no default shown for {', '.join(missing)}"


def test_derived_defaults_survive_the_markup():
    text = _help(("mission",))
    assert "[default: mission-ENV-GOAL-PLANNER-SEED.mcap in recordings/" in text
    assert "explore-ENV-SEED.mcap in recordings/; when it is missing, a full exploration" in text
    assert "[default: FILE.plot.png" in _help(("plot",))


def test_every_command_that_records_takes_record_and_out():
    for name in ("demo", "drive", "explore", "mission"):
        command = dict(COMMANDS)[(name,)]
        record = next(p for p in command.params if p.name in ("record", "out_file"))
        assert {"--record", "--out"} <= set(record.opts), name


@pytest.mark.parametrize("path", [c[0] for c in COMMANDS], ids=[" ".join(c[0]) for c in COMMANDS])
def test_help_on_100_columns_cuts_nothing(path):
    assert "…" not in _help(path, 100)
