"""vmnav configuration: one pydantic model per subsystem under a `BaseSettings` root.

Every number that steers behaviour is a named, typed field with its unit in the name and its
default here (the paper's value where the paper gives one). Sources, strongest first: explicit
overrides (CLI flags), environment variables (`VMNAV_RUN__SEED=3`), a TOML/JSON file
(`--config FILE`), these defaults. A run writes its resolved config into its recording.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from vmnav.shared.errors import ConfigError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RunConfig(_Section):
    seed: int = Field(0, ge=0, description="master seed; every random draw derives from it")
    tick_hz: float = Field(10.0, gt=0, description="lockstep tick rate of the clock master, Hz")
    max_sim_time_s: float = Field(600.0, gt=0, description="a run stops at this simulated time, s")
    stall_timeout_s: float = Field(
        120.0, gt=0, description="wall seconds without progress before a run is declared stalled"
    )
    startup_timeout_s: float = Field(
        60.0, gt=0, description="wall seconds for every service process to come up"
    )

    @property
    def tick_ns(self) -> int:
        return round(1e9 / self.tick_hz)


class ZenohConfig(_Section):
    config_file: Path | None = Field(
        None, description="a Zenoh JSON5 config for every session (distributed runs, TLS, auth)"
    )
    router_endpoint: str = Field(
        "", description="the router to connect to; empty: the launcher hosts one on loopback"
    )
    listen_endpoint: str = Field(
        "tcp/127.0.0.1:0", description="where service peers listen (loopback only by default)"
    )


class RecorderConfig(_Section):
    chunk_size_bytes: int = Field(
        1 << 20, gt=0, description="MCAP chunk size; a killed recorder keeps every closed chunk"
    )
    compression: str = Field("zstd", pattern="^(zstd|lz4|none)$")


class ToyConfig(_Section):
    """The toy plant and controller that exercise the bus until the real services land."""

    mass_kg: float = Field(100.0, gt=0, description="toy plant mass")
    damping_ns_per_m: float = Field(50.0, ge=0, description="toy plant linear damping")
    velocity_noise_mps: float = Field(0.05, ge=0, description="toy DVL white noise sigma")
    sample_hz: float = Field(50.0, gt=0, description="toy plant integration and DVL rate")
    target_xy_m: tuple[float, float] = (20.0, 10.0)
    gain_n_per_m: float = Field(10.0, ge=0, description="toy controller position gain")
    gain_ns_per_m: float = Field(60.0, ge=0, description="toy controller velocity gain")
    tolerance_m: float = Field(0.5, gt=0, description="toy controller: target reached within")
    load_bytes: int = Field(1024, ge=0, description="payload size of each toy load service")


class VmnavConfig(BaseSettings):
    """The resolved configuration of one run."""

    model_config = SettingsConfigDict(
        env_prefix="VMNAV_", env_nested_delimiter="__", extra="forbid", frozen=True
    )

    run: RunConfig = RunConfig()
    zenoh: ZenohConfig = ZenohConfig()
    recorder: RecorderConfig = RecorderConfig()
    toy: ToyConfig = ToyConfig()

    def with_overrides(self, **sections: dict[str, Any]) -> VmnavConfig:
        """A copy with some fields of some sections replaced, validated."""
        data = self.model_dump()
        for section, values in sections.items():
            data[section] = {**data[section], **values}
        return _validate(data)

    def to_json(self) -> str:
        return self.model_dump_json()


def _validate(data: dict[str, Any]) -> VmnavConfig:
    try:
        return VmnavConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise ConfigError(f"config {where}: {first['msg']} (got {first.get('input')!r})") from None


def load_config(path: Path | None = None, **sections: dict[str, Any]) -> VmnavConfig:
    """Defaults < file < environment < `sections` overrides."""
    file_data: dict[str, Any] = {}
    if path is not None:
        file_data = _read_file(Path(path))
    try:
        env_cfg = VmnavConfig(**file_data)  # environment variables win over the file
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise ConfigError(f"config {where}: {first['msg']}") from None
    return env_cfg.with_overrides(**sections) if sections else env_cfg


def config_from_json(text: str) -> VmnavConfig:
    """Rebuild a resolved config (from a run manifest or a recording), ignoring the environment."""
    return VmnavConfig.model_validate_json(text)  # validation alone reads no environment


def _read_file(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        if path.suffix == ".toml":
            return tomllib.loads(path.read_text())
        if path.suffix == ".json":
            return json.loads(path.read_text())
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(
            f"config file {path} is not valid {path.suffix[1:].upper()}: {exc}"
        ) from None
    raise ConfigError(f"config file {path}: use a .toml or .json file")
