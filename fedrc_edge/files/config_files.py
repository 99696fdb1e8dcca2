"""TOML files a user writes — `--config` files of init/ingest/merge, experiments, partitions —
checked against a JSON Schema that rejects unknown keys before any value is used (a typo
such as ``local_step = 1`` used to be ignored silently)."""

from __future__ import annotations

import difflib
import inspect
import tomllib
import types
import typing
from collections.abc import Callable
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

from ..errors import FedrcError
from . import bounded_json
from .small_files import read_small
from .storage import PathOrURL, is_url


@lru_cache(maxsize=4)
def packaged_schema(name: str) -> dict[str, Any]:
    """One of the schemas shipped in ``fedrc_edge/schemas/`` (formats/ links to them)."""
    text = resources.files("fedrc_edge").joinpath(f"schemas/{name}.schema.json").read_text()
    doc: dict[str, Any] = bounded_json.loads(text)
    return doc


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """A TOML file a user wrote: a regular file, bounded (``small_files``), then parsed."""
    p = Path(path)
    data = read_small(p, what)
    try:
        return tomllib.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise FedrcError(f"{p}: cannot read {what}: {exc}") from exc


def validate(doc: Any, schema: dict[str, Any], where: str) -> None:
    """One line naming the first bad key (with a suggestion for a misspelt one)."""
    import jsonschema

    errors = sorted(jsonschema.Draft202012Validator(schema).iter_errors(doc),
                    key=lambda e: (list(e.absolute_path), e.validator != "additionalProperties"))
    if not errors:
        return
    err = errors[0]
    loc = ".".join(str(p) for p in err.absolute_path)
    if err.validator == "additionalProperties" and isinstance(err.instance, dict):
        known = set(err.schema.get("properties") or {})
        extra = sorted(set(err.instance) - known)
        key = extra[0] if extra else "?"
        close = difflib.get_close_matches(key, sorted(known), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise FedrcError(f"{where}: unknown key {'.'.join(filter(None, [loc, key]))!r}{hint}")
    raise FedrcError(f"{where}: {loc or '(top)'}: {err.message}")


def read_checked(path: str | Path, schema: str, what: str) -> dict[str, Any]:
    """A TOML file validated against a packaged schema."""
    doc = read_toml(path, what)
    validate(doc, packaged_schema(schema), str(path))
    return doc


# --- `--config FILE.toml` for commands -----------------------------------------------------

_JSON_TYPES = {int: {"type": "integer"}, float: {"type": "number"},
               bool: {"type": "boolean"}, str: {"type": "string"}, Path: {"type": "string"},
               PathOrURL: {"type": "string"}}
_PATHS = (Path, PathOrURL)
NOT_CONFIGURABLE = ("config", "as_json")


def command_schema(fn: Callable[..., Any]) -> tuple[dict[str, Any], set[str]]:
    """A schema of the command function's parameters (TOML keys are their Python names),
    and the names that are paths."""
    hints = typing.get_type_hints(fn)
    props: dict[str, Any] = {}
    paths: set[str] = set()
    for name in inspect.signature(fn).parameters:
        if name in NOT_CONFIGURABLE:
            continue
        tp = hints[name]
        args = [a for a in typing.get_args(tp) if a is not type(None)] \
            if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union else [tp]
        base = args[0]
        if typing.get_origin(base) is list:
            item = typing.get_args(base)[0]
            props[name] = {"type": "array", "items": _JSON_TYPES[item]}
            paths |= {name} if item in _PATHS else set()
        else:
            props[name] = _JSON_TYPES[base]
            paths |= {name} if base in _PATHS else set()
    return {"type": "object", "additionalProperties": False, "properties": props}, paths


def _beside(base: Path, value: str) -> str:
    """A config file's path value, relative to the file's folder; URLs as written."""
    return value if is_url(value) else str(base / value)


def command_defaults(fn: Callable[..., Any], path: str | Path) -> dict[str, Any]:
    """A config file's values as defaults of a command (click's default_map): validated, and
    relative paths taken from the config file's folder. Command-line flags still win."""
    doc = read_toml(path, "config")
    schema, paths = command_schema(fn)
    validate(doc, schema, str(path))
    base = Path(path).parent
    out: dict[str, Any] = {}
    for key, value in doc.items():
        if key in paths:
            value = [_beside(base, v) for v in value] if isinstance(value, list) \
                else _beside(base, value)
        out[key] = value
    return out
