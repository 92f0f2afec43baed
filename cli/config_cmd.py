"""`vmnav config`: the resolved configuration, one row per value, with its unit and the source it
came from (a flag of a run command overrides all of these; `vmnav config` shows what the run
starts from)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from vmnav.shared.config import VmnavConfig, load_config

# unit of a field from the end of its name, longest first (shared/config.py names every unit)
_SUFFIX_UNITS = (
    ("_ns2_per_m2", "N s^2/m^2"), ("_nms2_per_rad2", "N m s^2/rad^2"),
    ("_nms_per_rad", "N m s/rad"), ("_ns_per_m", "N s/m"), ("_n_per_m", "N/m"),
    ("_kgm2", "kg m^2"), ("_kg", "kg"), ("_mps", "m/s"), ("_radps", "rad/s"), ("_hz", "Hz"),
    ("_deg", "deg"), ("_rad", "rad"), ("_nm", "N m"), ("_n", "N"), ("_bytes", "bytes"),
    ("_percent", "%"), ("_per_m", "1/m"), ("_per_image", "1/image"), ("_m", "m"), ("_s", "s"),
)


def unit_of(name: str, description: str = "") -> str:
    for suffix, unit in _SUFFIX_UNITS:
        if name.endswith(suffix):
            return unit
    if name.endswith("_sigmas") and description.split(":")[-1].strip().startswith("m, m, rad"):
        return "m, m, rad"
    return ""


def _leaves(model: BaseModel, prefix: str = ""):  # type: ignore[no-untyped-def]
    for name, field in type(model).model_fields.items():
        value = getattr(model, name)
        key = f"{prefix}{name}"
        if isinstance(value, BaseModel):
            yield from _leaves(value, key + ".")
        elif isinstance(value, dict) and value:  # [services]: one row per swapped service
            for k, v in value.items():
                yield f"{key}.{k}", v, field.description or ""
        else:
            yield key, value, field.description or ""


def _in_file(data: dict[str, Any], key: str) -> bool:
    node: Any = data
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def _env_var(key: str, environ: dict[str, str]) -> str | None:
    """The environment variable that sets `key` (the leaf, or a section given as JSON)."""
    upper = {k.upper(): k for k in environ}
    parts = key.split(".")
    for n in range(len(parts), 0, -1):
        name = "VMNAV_" + "__".join(parts[:n]).upper()
        if name in upper:
            return upper[name]
    return None


def show(value: Any) -> str:
    """A value as the table prints it."""
    if value is None:
        return "none"
    if isinstance(value, tuple):
        return "(" + ", ".join(show(v) for v in value) + ")"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return str(value) if isinstance(value, Path) else value


def config_rows(path: Path | None, section: str | None = None,
                environ: dict[str, str] | None = None) -> list[dict[str, Any]]:
    """One row per configuration value: key, value (as JSON has it), unit, source,
    description."""
    from vmnav.shared.config import _read_file

    environ = dict(os.environ) if environ is None else environ
    cfg: VmnavConfig = load_config(path)
    file_data = _read_file(Path(path)) if path is not None else {}
    rows = []
    for key, value, description in _leaves(cfg):
        if section and not (key == section or key.startswith(section + ".")):
            continue
        var = _env_var(key, environ)
        source = (f"env {var}" if var else f"file {path}" if _in_file(file_data, key)
                  else "default")
        rows.append({"key": key, "value": _plain(value), "unit": unit_of(key, description),
                     "source": source, "description": description})
    return rows
