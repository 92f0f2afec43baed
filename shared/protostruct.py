"""Frozen dataclasses carried as protobuf messages whose schema is built from the dataclass itself.

A `@proto_struct("vmnav.Truth")` class keeps the keyword constructor and the attributes of a plain
message, and gets a protobuf message class `PROTO` (package `vmnav`, one .proto file per message)
with one field per dataclass field, numbered in declaration order: float -> double, int ->
sint64, bool -> bool, str -> string, bytes -> bytes, tuple[float, ...] -> packed repeated double.
A generic reader (mcap-protobuf-support) decodes it from the FileDescriptorSet stored in the
recording, with no vmnav code. New fields go at the end, so old payloads still parse.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_F = descriptor_pb2.FieldDescriptorProto
_SCALARS: dict[Any, tuple[int, Callable[[Any], Any]]] = {
    float: (_F.TYPE_DOUBLE, float),
    int: (_F.TYPE_SINT64, int),
    bool: (_F.TYPE_BOOL, bool),
    str: (_F.TYPE_STRING, str),
    bytes: (_F.TYPE_BYTES, bytes),
}


def _field_kind(hint: Any) -> tuple[int, bool, Callable[[Any], Any]]:
    """(protobuf type, repeated, converter) of a dataclass field's type hint."""
    if hint in _SCALARS:
        kind, conv = _SCALARS[hint]
        return kind, False, conv
    args = typing.get_args(hint)
    if typing.get_origin(hint) is tuple and len(args) == 2 and args[1] is Ellipsis:
        kind, conv = _SCALARS[args[0]]
        return kind, True, conv
    raise TypeError(f"no protobuf field for type {hint!r}")


def _message_class(full_name: str, fields: list[tuple[str, int, bool]]) -> Any:
    package, name = full_name.rsplit(".", 1)
    fdp = descriptor_pb2.FileDescriptorProto(
        name=f"{package}/{name}.proto", package=package, syntax="proto3"
    )
    msg = fdp.message_type.add(name=name)
    for number, (fname, kind, repeated) in enumerate(fields, start=1):
        label = _F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL
        msg.field.add(name=fname, number=number, type=kind, label=label)
    pool = descriptor_pool.Default()
    try:
        descriptor = pool.FindMessageTypeByName(full_name)
    except KeyError:
        pool.Add(fdp)
        descriptor = pool.FindMessageTypeByName(full_name)
    return message_factory.GetMessageClass(descriptor)


def proto_struct(full_name: str) -> Callable[[type], type]:
    """Make `cls` a frozen dataclass with a protobuf message class `PROTO` named `full_name`,
    and `to_proto` / `from_proto` between the two."""

    def wrap(cls: type) -> type:
        cls = dataclasses.dataclass(frozen=True)(cls)
        hints = typing.get_type_hints(cls)
        spec = [(f.name, *_field_kind(hints[f.name])) for f in dataclasses.fields(cls)]
        proto_cls = _message_class(full_name, [(n, k, r) for n, k, r, _ in spec])

        def to_proto(self: Any) -> Any:
            values = {}
            for name, _kind, repeated, conv in spec:
                value = getattr(self, name)
                values[name] = [conv(v) for v in value] if repeated else conv(value)
            return proto_cls(**values)

        def from_proto(klass: type, proto: Any) -> Any:
            values = {}
            for name, _kind, repeated, conv in spec:
                value = getattr(proto, name)
                values[name] = tuple(conv(v) for v in value) if repeated else conv(value)
            return klass(**values)

        cls.PROTO = proto_cls  # type: ignore[attr-defined]
        cls.to_proto = to_proto  # type: ignore[attr-defined]
        cls.from_proto = classmethod(from_proto)  # type: ignore[attr-defined]
        return cls

    return wrap
