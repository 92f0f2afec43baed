"""Checks that fail at once, before a run starts: a Zenoh endpoint that cannot be valid, a Zenoh
config file that does not parse, a TCP port that is taken.

Zenoh itself would only retry an unusable endpoint until the launcher gives up waiting for the
services, a minute later, with a message that does not say why.
"""

from __future__ import annotations

import ipaddress
import re
import socket
from pathlib import Path
from typing import Any

from vmnav.shared.errors import ConfigError, RunError

DEFAULT_HOST = "127.0.0.1"
FOXGLOVE_PORT = 8765  # where Foxglove looks for a live WebSocket connection by default
IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
_HOSTNAME = re.compile(r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?\.?)+$")


def check_endpoint(endpoint: str, what: str = "Zenoh endpoint") -> None:
    """`proto/address[?metadata][#config]`, e.g. `tcp/127.0.0.1:7447`, `tcp/[::1]:7447`,
    `tls/router.example.com:7447`. Raises ConfigError naming what is wrong."""
    def bad(why: str) -> ConfigError:
        return ConfigError(f"invalid {what} {endpoint!r}: {why}")

    proto, sep, rest = endpoint.partition("/")
    if not sep or not rest:
        raise bad("expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if proto in OTHER_PROTOCOLS:
        return
    if proto not in IP_PROTOCOLS:
        raise bad(f"unknown protocol {proto!r} (known: "
                  f"{', '.join(IP_PROTOCOLS + OTHER_PROTOCOLS)})")
    host, colon, port = address.rpartition(":")
    if not colon or not host:
        raise bad("expected HOST:PORT after the protocol")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise bad(f"port {port!r} is not 0..65535")
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise bad(f"{host} is not an IPv6 address") from None
    elif re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise bad(f"{host} is not an IPv4 address") from None
    elif not _HOSTNAME.match(host):
        raise bad(f"{host!r} is not a host name")


def check_zenoh_config(zenoh_config: Any) -> None:
    """The `zenoh` section of vmnav's config: its router endpoint, and its config file (it
    exists, parses, and every listen / connect endpoint in it is valid)."""
    if zenoh_config.router_endpoint:
        check_endpoint(zenoh_config.router_endpoint, "zenoh.router_endpoint")
    if zenoh_config.listen_endpoint:
        check_endpoint(zenoh_config.listen_endpoint, "zenoh.listen_endpoint")
    path = zenoh_config.config_file
    if path is None:
        return
    if not Path(path).is_file():
        raise ConfigError(f"Zenoh config file {path} does not exist")
    import json

    import zenoh

    try:
        cfg = zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises its own ZError
        why = " ".join(str(exc).split())  # zenoh's message spans lines: keep one
        raise ConfigError(f"Zenoh config file {path} is invalid: {why}") from None
    for key in ("connect/endpoints", "listen/endpoints"):
        try:
            endpoints = json.loads(cfg.get_json(key))
        except Exception:  # the key is absent
            continue
        if isinstance(endpoints, dict):  # per-mode endpoints: {router: [...], peer: [...]}
            endpoints = [e for v in endpoints.values() for e in (v or [])]
        for ep in endpoints or []:
            check_endpoint(str(ep), f"endpoint in {path} ({key})")


def check_port_free(host: str, port: int) -> None:
    """Fail at once, before a run starts, when a server could not listen on host:port."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise RunError(f"port {port} on {host} is taken ({exc.strerror}): the live Foxglove "
                           f"server cannot listen there; choose another with --foxglove PORT"
                           ) from None
