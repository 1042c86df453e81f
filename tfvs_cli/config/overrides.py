"""Dotted overrides of a configuration mapping: ``{"stop.max_iterations": 600}``.

The keys are checked when the result is validated by its model, which names the file and
the key; here only the path is walked. ``controller.params.<method>`` takes a method name
whole, so that ``controller.params.2.5d.k`` reaches method ``2.5d``.
"""

from __future__ import annotations

import copy

from tfvs_cli.errors import ConfigError


def _split(dotted: str) -> list[str]:
    from tfvs_cli.control.registry import METHODS

    parts = dotted.split(".")
    if parts[:2] == ["controller", "params"] and len(parts) > 2:
        rest = ".".join(parts[2:])
        for m in sorted(METHODS, key=len, reverse=True):
            if rest == m or rest.startswith(m + "."):
                return parts[:2] + [m] + (rest[len(m) + 1:].split(".") if rest != m else [])
    return parts


def apply_dotted(data: dict, overrides, source: str, key: str) -> dict:
    """A deep copy of ``data`` with every dotted key of ``overrides`` set.

    Raises
    ------
    ConfigError
        ``overrides`` is not a mapping, a key is not a dotted name, or a path crosses a
        value that is not a mapping.
    """
    if overrides is None:
        return copy.deepcopy(data)
    if not isinstance(overrides, dict):
        raise ConfigError(f"{source}: {key}: expected a mapping of dotted keys, got "
                          f"{overrides!r}")
    out = copy.deepcopy(data)
    for dotted, value in overrides.items():
        if not isinstance(dotted, str) or not dotted or "" in dotted.split("."):
            raise ConfigError(f"{source}: {key}: {dotted!r} is not a dotted key")
        parts = _split(dotted)
        node = out
        for i, part in enumerate(parts[:-1]):
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(f"{source}: {key}.{dotted}: {'.'.join(parts[:i + 1])} is "
                                  "not a mapping")
            node = nxt
        node[parts[-1]] = copy.deepcopy(value)
    return out
