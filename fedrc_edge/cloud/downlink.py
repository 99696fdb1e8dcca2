"""Globals down as deltas (issue 46; formats/codecs.md §5): the cloud turns the merge's
exact global into the global every party trains from, ``G_{r-1} + decode(delta)``, and
publishes the delta beside it. The cloud keeps what the encoding dropped (its carry) and
adds it to the next round's delta, as the edges do for theirs: the global follows the
exact aggregate over the rounds, and the global the edges rebuild is bit for bit the one
the cloud publishes and merges the next round against.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import torch

from ..codecs import Codec
from ..files import storage
from ..formats.checkpoint import Written, load_all, stage_checkpoint
from ..formats.global_delta import DeltaRecord, encode_global, write_delta
from ..formats.header import CodecRecord
from ..formats.safetensors_io import SafetensorsFile, write_file
from ..formats.signing import SIGNATURE_TENSOR, SigningKey

CARRY_KEY = "fedrc-cloud-carry"


@dataclass(frozen=True)
class Downlink:
    """What the cloud published for a round: the global (whole) and its delta."""

    global_: Written
    global_bytes: int
    delta_path: str
    delta_sha256: str
    delta_bytes: int


def publish_global(exact: str | Path, prev: str | Path, prev_sha256: str, out: str | Path,
                   delta_out: str | Path, c: Codec, carry_in: str | Path | None,
                   carry_out: str | Path, sign_key: SigningKey | None = None,
                   force: bool = False) -> Downlink:
    """The round's global from the merge's ``exact`` one: each parameter (and parameter
    state) tensor ``prev + decode(encode(exact - prev + carry))``, the rest as merged, the
    header as merged with the federation's codec; then its delta against ``prev`` and the
    cloud's next carry (at ``carry_out``, a safetensors file only the cloud reads)."""
    header, values = load_all(exact)
    values.pop(SIGNATURE_TENSOR, None)
    _, prev_values = load_all(prev)
    carry = {k: t for k, t in _read_carry(carry_in).items()  # another layout's: none
             if k in values and t.shape == values[k].shape and t.dtype == torch.float32}
    published, encoded, left = encode_global(c, values, prev_values, carry)
    record = CodecRecord.from_json(c.record())
    head = replace(header, codec=record)
    staged = stage_checkpoint(out, head, published, force=force, sign_key=sign_key)
    try:
        staged.publish()
    except BaseException:
        staged.abort()
        raise
    written, size = Written(str(out), staged.sha256, staged.header), staged.size
    rec = DeltaRecord(head.round, prev_sha256, written.sha256, size, record)
    dsha, dsize = write_delta(delta_out, out, encoded, rec, force=force)
    write_file(carry_out, left or {"none": torch.zeros(0)}, {CARRY_KEY: str(head.round)},
               force=True)
    return Downlink(written, size, str(delta_out), dsha, dsize)


def _read_carry(path: str | Path | None) -> dict[str, torch.Tensor]:
    if path is None or not storage.is_file(storage.location(path)):
        return {}
    with SafetensorsFile(path) as f:
        return {k: t for k, t in f.iter_tensors() if k != "none"}
