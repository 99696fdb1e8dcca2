"""Update codecs (issue 46; formats/codecs.md): one class per codec, chosen by name and
parameters as ``NAME[:PARAM=VALUE,...]`` (``int8:block=128``, ``topk:k=0.01,values=int8``).
``none`` is today's files: the whole model in float32."""

from __future__ import annotations

from .base import SIDE_PREFIX, Codec, CodecError, Encoded, side_name
from .blockwise import Int8
from .half import BF16, F16
from .none import NoCodec
from .topk import TopK

CODECS: dict[str, type[Codec]] = {c.name: c for c in (NoCodec, F16, BF16, Int8, TopK)}

__all__ = ["CODECS", "SIDE_PREFIX", "Codec", "CodecError", "Encoded", "codec", "parse_codec",
           "side_name"]


def codec(name: str, values: dict[str, float | str] | None = None) -> Codec:
    """The codec ``name`` with its parameter values, checked (unknown: wrong use, exit 2)."""
    from ..errors import UsageError
    cls = CODECS.get(name)
    if cls is None:
        raise UsageError(f"unknown codec {name!r} (known: {', '.join(CODECS)})")
    return cls(dict(values or {}))


def parse_codec(text: str) -> Codec:
    """``NAME[:PARAM=VALUE,...]`` as given to ``--compress``."""
    from ..errors import UsageError
    name, _, rest = text.partition(":")
    values: dict[str, float | str] = {}
    for item in filter(None, rest.split(",")):
        key, eq, raw = item.partition("=")
        if not eq or not key:
            raise UsageError(f"--compress {text!r}: {item!r} is not PARAM=VALUE")
        try:
            values[key.strip()] = float(raw)
        except ValueError:
            values[key.strip()] = raw.strip()
    return codec(name.strip(), values)
