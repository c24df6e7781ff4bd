"""``--set KEY=VALUE`` overrides, parsed in one place for every command (colde-sim, colde-train,
colde-reconstruct, the benchmarks): VALUE is JSON where it parses as JSON (numbers, true, null,
lists), a string otherwise; KEY is dotted (``loss.alpha``, ``tracker.method``)."""

from __future__ import annotations

import json


def parse(items: list[str]) -> dict[str, object]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": 1, "c": "x"}``."""
    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def nested(flat: dict[str, object]) -> dict:
    """``{"a.b": 1}`` -> ``{"a": {"b": 1}}`` (for the config loaders that take nested dicts)."""
    out: dict = {}
    for key, value in flat.items():
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"--set {key}: {p} is not a section")
        node[leaf] = value
    return out
