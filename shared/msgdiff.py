"""Where two messages of one topic differ, in a few words: the first field whose values differ
(a path into the message, such as `poses[3][0]`), both values, and how many values differ."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from pydantic import BaseModel

from vmnav.shared import topics
from vmnav.shared.errors import VmnavError


def describe(topic: str, recorded: bytes, rerun: bytes) -> str:
    """The first difference between a recorded payload of `topic` and a re-run's, in words."""
    if recorded == rerun:
        return "identical"
    try:
        cls = topics.message_type(topic)
        a, b = cls.decode(recorded), cls.decode(rerun)
    except VmnavError:
        return f"payload differs ({len(recorded)} bytes recorded, {len(rerun)} re-run)"
    return first_change(a, b) or "the payload bytes differ, the decoded values do not"


def _tree(value: Any) -> Any:
    """A message as plain values: dicts of fields, sequences, arrays and scalars."""
    if isinstance(value, BaseModel):
        return {k: getattr(value, k) for k in type(value).model_fields}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    return value


def _show(value: Any) -> str:
    if isinstance(value, float | np.floating):
        return f"{float(value):.9g}"
    if isinstance(value, bytes | bytearray):
        return f"{len(value)} bytes"
    text = repr(value.item() if isinstance(value, np.generic) else value)
    return text if len(text) <= 40 else text[:37] + "..."


def _same_scalar(a: Any, b: Any) -> bool:
    if isinstance(a, float | np.floating) and isinstance(b, float | np.floating):
        return bool(a == b or (np.isnan(a) and np.isnan(b)))
    return bool(a == b)


def _array_change(a: np.ndarray, b: np.ndarray, path: str) -> str | None:
    if a.shape != b.shape:
        return f"{path or 'value'}: shape {a.shape} recorded, {b.shape} re-run"
    if a.dtype.kind in "fc" or b.dtype.kind in "fc":
        same = (a == b) | (np.isnan(a) & np.isnan(b))
    else:
        same = a == b
    where = np.flatnonzero(~np.asarray(same))
    if not where.size:
        return None
    i = np.unravel_index(where[0], a.shape)
    at = "".join(f"[{k}]" for k in i)
    more = f" ({where.size} of {a.size} values differ)" if where.size > 1 else ""
    return f"{path}{at}: {_show(a[i])} recorded, {_show(b[i])} re-run{more}"


def first_change(a: Any, b: Any, path: str = "") -> str | None:
    """The first place where `a` and `b` differ, depth first in field order; None if nowhere."""
    a, b = _tree(a), _tree(b)
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return _array_change(np.asarray(a), np.asarray(b), path)
    if isinstance(a, dict) and isinstance(b, dict):
        for k in dict.fromkeys([*a, *b]):
            change = first_change(a.get(k), b.get(k), f"{path}.{k}" if path else str(k))
            if change:
                return change
        return None
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        if len(a) != len(b):
            return f"{path or 'value'}: {len(a)} items recorded, {len(b)} re-run"
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            change = first_change(x, y, f"{path}[{k}]")
            if change:
                return change
        return None
    if _same_scalar(a, b):
        return None
    return f"{path or 'value'}: {_show(a)} recorded, {_show(b)} re-run"
