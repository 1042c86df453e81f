"""What every config model shares: frozen, strict, no unknown keys, one error format.

Validation errors become :class:`~tfvs_cli.errors.ConfigError` with the message
``file: dotted.key: message`` (list items as ``key[i]``), the project's phrasing for the
common cases (``unknown key``, ``must be >= 0, got -1``, ``expected a number, got 'x'``).
"""

from __future__ import annotations

import re
from typing import Annotated, Any, ClassVar

from pydantic import BaseModel, BeforeValidator, ConfigDict, ValidationError, model_serializer

from tfvs_cli.errors import ConfigError


class Frozen(BaseModel):
    """Base of the config models: immutable after validation, strict types, finite floats,
    unknown keys refused; fields whose names are not identifiers use aliases."""

    model_config = ConfigDict(frozen=True, strict=True, extra="forbid", allow_inf_nan=False,
                              populate_by_name=True, validate_default=False)

    #: Keys added after a study was first shipped, left out of the dump while they hold the
    #: value given here (the behaviour from before they existed), so that the configuration
    #: hash and the run ids of every older configuration stay the same and resume works.
    OMITTED_AT: ClassVar[dict[str, Any]] = {}

    @model_serializer(mode="wrap")
    def _omit_neutral_keys(self, handler, info):
        out = handler(self)
        if (info.context or {}).get("omit_neutral"):
            for key, neutral in self.OMITTED_AT.items():
                if key in out and out[key] == neutral:
                    del out[key]
        return out

    def dump(self) -> dict:
        """The plain, JSON-ready mapping of the model (aliases as keys), without the keys of
        :attr:`OMITTED_AT` that hold their neutral value (this is what hashes and logs see)."""
        return self.model_dump(mode="json", by_alias=True, context={"omit_neutral": True})


def exactly(n: int, what: str = "numbers"):
    """A before-validator: a list of exactly ``n`` items (a clear message otherwise)."""

    def check(v):
        if isinstance(v, list) and len(v) != n:
            raise ValueError(f"expected {n} {what}, got {len(v)}")
        return v

    return BeforeValidator(check)


def at_least(n: int, what: str):
    """A before-validator: a list of at least ``n`` items."""

    def check(v):
        if isinstance(v, list) and len(v) < n:
            raise ValueError(f"at least {n} {what} are needed, got {len(v)}")
        return v

    return BeforeValidator(check)


#: One rule for every name that becomes a file or folder name: letters, digits, ``_ . + -``,
#: starting with a letter or digit, at most 64 characters (no ``/``, no ``..``, no NUL).
SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}$")


def check_safe_name(v):
    """A before-validator: ``v`` must follow :data:`SAFE_NAME` (names that become paths)."""
    if isinstance(v, str) and (not SAFE_NAME.match(v) or ".." in v):
        raise ValueError(f"must be a safe file name (letters, digits, _ . + -, at most 64, "
                         f"no '..'), got {v[:80]!r}")
    return v


SafeName = Annotated[str, BeforeValidator(check_safe_name)]


def dotted(loc) -> str:
    """``('a', 'b', 0, 'c')`` as ``a.b[0].c``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "<top>"


def _message(err: dict) -> str:
    kind, ctx, got = err["type"], err.get("ctx", {}), err.get("input")
    if kind == "extra_forbidden":
        return "unknown key"
    if kind == "missing":
        return "missing"
    if kind in ("greater_than_equal", "less_than_equal", "greater_than", "less_than"):
        op, bound = {"greater_than_equal": (">=", "ge"), "less_than_equal": ("<=", "le"),
                     "greater_than": (">", "gt"), "less_than": ("<", "lt")}[kind]
        return f"must be {op} {ctx[bound]}, got {got!r}"
    if kind == "finite_number":
        return "must be finite"
    if kind in ("float_type", "float_parsing"):
        return f"expected a number, got {got!r}"
    if kind in ("int_type", "int_parsing", "int_from_float"):
        return f"expected an integer, got {got!r}"
    if kind in ("bool_type", "bool_parsing"):
        return f"expected true or false, got {got!r}"
    if kind == "string_type":
        return f"expected a string, got {got!r}"
    if kind in ("list_type", "tuple_type"):
        return f"expected a list, got {got!r}"
    if kind in ("dict_type", "model_type", "model_attributes_type"):
        return f"expected a mapping, got {got!r}"
    if kind == "literal_error":
        choices = str(ctx.get("expected", "?")).replace("'", "").replace(" or ", ", ")
        return f"must be one of {choices}, got {got!r}"
    if kind in ("too_short", "too_long"):
        n = ctx.get("min_length") if kind == "too_short" else ctx.get("max_length")
        return f"expected {'at least' if kind == 'too_short' else 'at most'} {n} items, got " \
               f"{ctx.get('actual_length', '?')}"
    if kind == "union_tag_invalid":
        tags = str(ctx.get("expected_tags", "")).replace("'", "")
        return f"{ctx.get('discriminator', 'type').strip(chr(39))}: must be one of {tags}, " \
               f"got {ctx.get('tag')!r}"
    if kind == "union_tag_not_found":
        return f"{ctx.get('discriminator', 'type').strip(chr(39))}: missing"
    if kind == "value_error":
        return str(ctx.get("error", err["msg"]))
    return err["msg"]


#: Tags of tagged unions by field name (e.g. the perturbation kinds); pydantic puts the tag
#: in error paths.
UNION_TAGS: dict[str, set[str]] = {}
_SCALARS = {"str", "int", "float", "bool", "dict", "list", "none"}


def _model_names(cls=None) -> set[str]:
    cls = cls or Frozen
    out = {cls.__name__}
    for sub in cls.__subclasses__():
        out |= _model_names(sub)
    return out


def _clean_loc(loc) -> tuple:
    """The user's path of an error: without the union branches pydantic inserts (type names,
    model names and the tags of tagged unions)."""
    names = _model_names()
    out, field = [], None
    for p in loc:
        if isinstance(p, str) and (p in _SCALARS or "[" in p or p in names
                                   or p.startswith("function-")
                                   or p in UNION_TAGS.get(field, ())):
            continue
        out.append(p)
        if isinstance(p, str):
            field = p
    return tuple(out)


def config_error(source: str, exc: ValidationError, prefix: str = "") -> ConfigError:
    """The first error of a pydantic validation as ``source: dotted.key: message``.

    A model validator names the key it checks by starting its message with ``key: ``.
    """
    err = exc.errors(include_url=False)[0]
    loc = _clean_loc(err["loc"])
    msg = _message(err)
    m = re.match(r"^([A-Za-z_][\w.\[\]]*): (.*)$", msg, re.S) \
        if err["type"] in ("value_error", "union_tag_invalid", "union_tag_not_found") else None
    if m:
        loc, msg = loc + tuple(m.group(1).split(".")), m.group(2)
    key = dotted(loc)
    if prefix:
        key = prefix if key == "<top>" else f"{prefix}.{key}"
    return ConfigError(f"{source}: {key}: {msg}")


def validate(model: type[Frozen], data: Any, source: str, prefix: str = ""):
    """``model`` validated from ``data``; errors as :class:`ConfigError` naming ``source``."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: {prefix or '<top>'}: expected a mapping, got {data!r}")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise config_error(source, exc, prefix) from None
