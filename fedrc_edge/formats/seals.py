"""Sealed names and signed records: how a federation's objects are attributed to the one
party allowed to write them (formats/federation.md §8, "Threat model").

A **seal** is the Ed25519 signature of a party over a statement naming the federation (its
base's sha256), a round, a role (``global``, ``record``, ``refused``, ``contribution``)
and the writer's id. Ed25519 signatures are deterministic (RFC 8032), so a writer always
computes the same seal for the same statement: the sealed name of edge A's contribution to
round 3 is fixed, two instances of A race for one create-only name, and nobody without A's
private key can compute it in advance to squat it. Any reader verifies a seal from the name
alone, with the writer's public key from the signed manifest, before reading a byte.

A seal attributes a *name*; the bytes behind it carry their own signature (a checkpoint's,
formats/checkpoint.md §7, or a record's ``signature`` field, below), so an object replaced
under a sealed name is refused too.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from functools import lru_cache
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from .signing import SigningKey

NAME_DOMAIN = b"fedrc-federation-name-v1\x00"
RECORD_DOMAIN = b"fedrc-federation-record-v1\x00"
SEAL_HEX = 128  # an Ed25519 signature in hex


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def name_statement(federation: str, round_: int, role: str, writer: str) -> bytes:
    """What a seal signs: the federation (its base's sha256), the round, the role, the
    writer's id."""
    return NAME_DOMAIN + _canonical({"federation": federation, "round": round_, "role": role,
                                     "writer": writer})


def seal(key: SigningKey, federation: str, round_: int, role: str, writer: str) -> str:
    """The writer's seal (hex) for one object of a round."""
    return key.private.sign(name_statement(federation, round_, role, writer)).hex()


@lru_cache(maxsize=256)
def _public(public_hex: str) -> Ed25519PublicKey | None:
    try:
        return Ed25519PublicKey.from_public_bytes(bytes.fromhex(public_hex))
    except ValueError:
        return None


def _holds(public_hex: str, signature_hex: str, message: bytes) -> bool:
    public = _public(public_hex)
    if public is None or len(signature_hex) != SEAL_HEX:
        return False
    try:
        public.verify(bytes.fromhex(signature_hex), message)
    except (InvalidSignature, ValueError):
        return False
    return True


def seal_holds(public_hex: str, seal_hex: str, federation: str, round_: int, role: str,
               writer: str) -> bool:
    """Whether ``seal_hex`` is ``writer``'s seal for that object (no I/O)."""
    return _holds(public_hex, seal_hex, name_statement(federation, round_, role, writer))


def _record_message(body: Mapping[str, Any], federation: str, role: str) -> bytes:
    digest = hashlib.sha256(_canonical({"federation": federation, "role": role,
                                        "body": dict(body)})).digest()
    return RECORD_DOMAIN + digest


def sign_record(body: Mapping[str, Any], key: SigningKey, federation: str, role: str
                ) -> dict[str, Any]:
    """``body`` with a ``signature`` field: the cloud's signature over the canonical body,
    the federation and the role (a record cannot be replayed as another kind of object or
    into another federation; its round is in the body)."""
    return {**body, "signature": key.private.sign(_record_message(body, federation, role)
                                                  ).hex()}


def record_holds(obj: Mapping[str, Any], public_hex: str, federation: str, role: str) -> bool:
    """Whether a record's ``signature`` field is the key's over the rest of it."""
    sig = obj.get("signature")
    if not isinstance(sig, str):
        return False
    body = {k: v for k, v in obj.items() if k != "signature"}
    return _holds(public_hex, sig, _record_message(body, federation, role))
