"""The files a command will write: checked before any long work starts, announced, and never
replaced unless the user named them or said --force.

A command collects its outputs as `Output`s (the path, and whether the user named it on the
command line, or it was derived from a path the user named) and calls `claim` once, before it
reads its inputs at length or starts a run. Every problem is one `OutputError` line.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from vmnav.shared.errors import VmnavError


class OutputError(VmnavError):
    """A file a command was asked to write cannot be written, or would replace one silently."""


@dataclass(frozen=True)
class Output:
    path: Path
    named: bool  # the user named it (or a path it is derived from): replacing it is asked for
    flag: str = "--out"  # the option that names it, for the error message


def _writable_dir(path: Path) -> None:
    """Create `path`'s missing parent directories; fail when they cannot be made or written."""
    parent = path.parent
    existing = parent
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        raise OutputError(f"cannot write {path}: {existing} is not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write {path}: {existing} is not writable")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None


def check(output: Output, force: bool) -> Path:
    """One output: a writable place, and no existing file replaced without being asked."""
    path = output.path
    if path.is_dir():
        raise OutputError(f"cannot write {path}: it is a directory")
    if path.exists():
        if not (output.named or force):
            raise OutputError(f"{path} exists (an earlier run wrote it); pass --force to "
                              f"replace it, or {output.flag} FILE to write elsewhere")
        if not os.access(path, os.W_OK):
            raise OutputError(f"cannot write {path}: it is not writable")
    _writable_dir(path)
    return path


def claim(outputs: list[Output], force: bool, announce=None) -> list[Path]:  # type: ignore[no-untyped-def]
    """Check every output before the work starts; `announce(text)` tells the user where the
    files will go (absolute paths: default paths are relative to the current directory)."""
    seen: dict[Path, Output] = {}
    for o in outputs:
        key = o.path.resolve()
        if key in seen:
            raise OutputError(f"{o.path} would be written twice ({seen[key].flag} and {o.flag})")
        seen[key] = o
        check(o, force)
    if announce is not None and outputs:
        announce("will write " + ", ".join(str(o.path.resolve()) for o in outputs))
    return [o.path for o in outputs]


def guard_input(source: Path, outputs: list[Output]) -> None:
    """A command must never write over the file it reads."""
    if source.exists():
        for o in outputs:
            if o.path.exists() and o.path.resolve() == source.resolve():
                raise OutputError(f"{o.flag} {o.path} is the input file; name another file")


def derived_metadata(source: Path, kind: str, config_json: str | None,
                     **extra: str) -> dict[str, dict[str, str]]:
    """The metadata of a file made offline from a recording (`vmnav vmap`, `vmnav replan`): its
    own command, versions and revision, the config it used; the source run's `vmnav.run` kept
    apart as `vmnav.source`, never passed off as this file's."""
    import sys

    from vmnav.shared.recording import read_metadata
    from vmnav.shared.runs import git_revision, package_versions
    from vmnav.shared.world import WORLD_RECORD

    src = read_metadata(source)
    src_run = src.get("vmnav.run", {})
    meta = {
        "vmnav.run": {"run_id": f"{src_run.get('run_id', 'offline')}-{kind}", "graph": kind,
                      "runner": "offline", "seed": src_run.get("seed", ""),
                      "command": " ".join(["vmnav", *sys.argv[1:]])},
        "vmnav.source": {"file": str(Path(source).resolve()), **src_run},
        "vmnav.versions": package_versions(),
        "vmnav.git": {"revision": git_revision()},
        f"vmnav.{kind}": {"source": str(source), **extra},
    }
    if config_json is not None:
        meta["vmnav.config"] = {"json": config_json}
    if WORLD_RECORD in src:  # the world it was made on travels with it
        meta[WORLD_RECORD] = src[WORLD_RECORD]
    return meta
