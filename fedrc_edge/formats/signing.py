"""Ed25519 keys, checkpoint signatures and rosters of trusted keys (formats/checkpoint.md §7).

A signed checkpoint carries its signer's public key in the fedrc header (``signer``) and a
64-byte signature as the last tensor of its data area, ``__fedrc__.signature``. The
signature covers every byte of the file before it (the length prefix, the whole JSON header
with every field and the signer's key, and every tensor byte), so one streaming SHA-256 pass
gives both the signed digest and the file's sha256. Ed25519 itself needs the whole message in
memory, so what is signed is a domain-separated digest of that prefix (as minisign's
pre-hashed mode does): ``DOMAIN + SHA-256(prefix)``.
"""

from __future__ import annotations

import hashlib
import os
import stat
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import FedrcError
from ..files.small_files import read_small
from .header import Signer

if TYPE_CHECKING:  # cryptography is imported where a key is used: `inspect` needs none
    from cryptography.hazmat.primitives.asymmetric.ed25519 import (
        Ed25519PrivateKey,
        Ed25519PublicKey,
    )

DOMAIN = b"fedrc-checkpoint-signature-v1\x00"
SIGNATURE_TENSOR = "__fedrc__.signature"
SIGNATURE_BYTES = 64
ALGORITHM = "ed25519"
KEY_BYTES = 64 << 10  # a PEM key is a few hundred bytes
CLOUD_ID = "cloud"  # the id global checkpoints carry, and the roster entry of the cloud's key
_HASH_PIECE = 1 << 20


class TrustError(FedrcError):
    """A checkpoint whose signature is missing, unknown, misattributed or wrong (exit 3).

    ``kind`` is one of ``unsigned``, ``unknown-signer``, ``wrong-signer``, ``bad-signature``,
    ``malformed``.
    """

    def __init__(self, message: str, kind: str) -> None:
        super().__init__(message)
        self.kind = kind


def fingerprint(public: Ed25519PublicKey) -> str:
    """SHA-256 of the raw 32-byte public key, in hex: what rosters and `keys show` name."""
    return hashlib.sha256(_raw(public)).hexdigest()


def _raw(public: Ed25519PublicKey) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


@dataclass(frozen=True)
class SigningKey:
    """A private key loaded for signing, with the record it leaves in a header."""

    private: Ed25519PrivateKey
    path: Path

    @property
    def public(self) -> Ed25519PublicKey:
        return self.private.public_key()

    def signer_record(self) -> Signer:
        """The header's ``signer`` field: algorithm, raw public key (hex), fingerprint."""
        return Signer(ALGORITHM, _raw(self.public).hex(), fingerprint(self.public))

    def sign_digest(self, digest: bytes) -> bytes:
        """The signature over the SHA-256 digest of a file's signed prefix."""
        return self.private.sign(DOMAIN + digest)


def new_key_pair(out: str | Path, force: bool = False) -> tuple[Path, Path, str]:
    """Write ``OUT.key`` (PKCS#8 PEM, mode 0600) and ``OUT.pub`` (SubjectPublicKeyInfo PEM);
    returns both paths and the fingerprint. Existing files are kept unless ``force``."""
    from ..files.atomic import write_bytes

    base = Path(out)
    key_path, pub_path = base.with_name(base.name + ".key"), base.with_name(base.name + ".pub")
    for p in (key_path, pub_path):
        if p.exists() and not force:
            raise FedrcError(f"{p} exists; pass --force to overwrite it")
    if base.parent.exists() and not base.parent.is_dir():
        raise FedrcError(f"{base.parent} is not a folder")
    base.parent.mkdir(parents=True, exist_ok=True, mode=0o700)  # `keys/cloud` in a new folder
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    private = Ed25519PrivateKey.generate()
    pem = private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                serialization.NoEncryption())
    pub = private.public_key().public_bytes(serialization.Encoding.PEM,
                                            serialization.PublicFormat.SubjectPublicKeyInfo)
    write_bytes(key_path, pem, force=force, mode=0o600)
    write_bytes(pub_path, pub, force=force, mode=0o644)
    return key_path, pub_path, fingerprint(private.public_key())


def load_signing_key(path: str | Path) -> SigningKey:
    """A private key file; refused when others can read it, as ssh refuses such keys."""
    p = Path(path)
    data = read_small(p, "private key", KEY_BYTES)
    if b"PUBLIC KEY" in data and b"PRIVATE KEY" not in data:
        raise FedrcError(f"{p}: is a public key, where a private key is expected (--sign-key "
                         f"takes the .key file `fedrc keys new` wrote beside the .pub)")
    mode = p.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise FedrcError(f"{p}: private key is readable by others (mode {stat.S_IMODE(mode):o});"
                         f" run: chmod 600 {p}")
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise FedrcError(f"{p}: not an unencrypted PEM private key") from exc
    if not isinstance(key, Ed25519PrivateKey):
        raise FedrcError(f"{p}: not an Ed25519 private key")
    return SigningKey(key, p)


def load_public_key(path: str | Path, private_ok: bool = True) -> Ed25519PublicKey:
    """A ``.pub`` file (PEM), or the public half of a ``.key`` file (unless
    ``private_ok`` is False: a roster names public keys, never a private one)."""
    p = Path(path)
    data = read_small(p, "key", KEY_BYTES)
    if b"PRIVATE KEY" in data and not private_ok:
        raise FedrcError(f"{p}: is a private key, where a public key is expected (a roster "
                         "names each party's .pub; keep the .key to its owner)")
    if b"-----BEGIN" not in data:
        raise FedrcError(f"{p}: not a key file (no PEM block), where an Ed25519 public key "
                         "(.pub, from `fedrc keys new`) is expected")
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    try:
        if b"PRIVATE KEY" in data:
            private = serialization.load_pem_private_key(data, password=None)
            key: Any = private.public_key()
        else:
            key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as exc:
        raise FedrcError(f"{p}: not a PEM Ed25519 key") from exc
    if not isinstance(key, Ed25519PublicKey):
        raise FedrcError(f"{p}: not an Ed25519 key")
    return key


@dataclass(frozen=True)
class Roster:
    """Which key may sign for which id (edge ids, and ``cloud`` for global checkpoints)."""

    source: str
    fingerprints: dict[str, str]
    public_keys: dict[str, str] = field(default_factory=dict)  # raw key (hex), where known

    def check(self, where: str, ident: str, signer: SignatureCheck) -> None:
        """Refuse a file that is unsigned, signed by an unknown key, or by another id's key."""
        if not signer.signed:
            raise TrustError(f"{where}: is not signed, and {self.source} requires signed "
                             "checkpoints", "unsigned")
        owners = sorted(i for i, fp in self.fingerprints.items() if fp == signer.fingerprint)
        if not owners:
            raise TrustError(f"{where}: signed by unknown key sha256:{signer.fingerprint} "
                             f"(not in {self.source})", "unknown-signer")
        if self.fingerprints.get(ident) != signer.fingerprint:
            raise TrustError(f"{where}: claims id {ident!r} but is signed with the key of "
                             f"{', '.join(repr(o) for o in owners)}", "wrong-signer")


def load_roster(path: str | Path) -> Roster:
    """A TOML file of ``ID = "KEY.pub"`` (a path relative to the file) or
    ``ID = "sha256:HEX"`` lines, or a folder of ``ID.pub`` files."""
    p = Path(path)
    fps: dict[str, str] = {}
    keys: dict[str, str] = {}
    if p.is_dir():
        for pub in sorted(p.glob("*.pub")):
            key = load_public_key(pub, private_ok=False)
            fps[pub.stem], keys[pub.stem] = fingerprint(key), _raw(key).hex()
    elif p.is_file():
        try:
            doc = tomllib.loads(read_small(p, "roster").decode("utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise FedrcError(f"{p}: not a TOML roster ({exc})") from exc
        for ident, value in doc.items():
            if not isinstance(value, str):
                raise FedrcError(f"{p}: {ident!r} must map to a key file or 'sha256:HEX'")
            fps[ident], public = _roster_entry(p, ident, value)
            if public is not None:
                keys[ident] = public
    else:
        raise FedrcError(f"{p}: no such roster file or folder")
    if not fps:
        raise FedrcError(f"{p}: the roster names no keys")
    owners: dict[str, str] = {}
    for ident, fp in sorted(fps.items()):
        first = owners.setdefault(fp, ident)
        if first != ident:  # one key for two ids would let one signer speak as both
            raise FedrcError(f"{p}: key sha256:{fp} is registered for both {first!r} and "
                             f"{ident!r}; give every id its own key")
    return Roster(str(p), fps, keys)


def _roster_entry(roster: Path, ident: str, value: str) -> tuple[str, str | None]:
    """A roster line's fingerprint, and the raw public key (hex) when it names a key file
    (a ``sha256:`` line gives only the fingerprint)."""
    if value.startswith("sha256:"):
        hexpart = value[len("sha256:"):].lower()
        if len(hexpart) != 64 or any(c not in "0123456789abcdef" for c in hexpart):
            raise FedrcError(f"{roster}: {ident!r} has a malformed fingerprint")
        return hexpart, None
    key_path = Path(value) if os.path.isabs(value) else roster.parent / value
    try:
        key = load_public_key(key_path, private_ok=False)
    except FedrcError as exc:
        raise FedrcError(f"{roster}: entry {ident!r}: {exc}") from exc
    return fingerprint(key), _raw(key).hex()


@dataclass(frozen=True)
class SignatureCheck:
    """What a file says about its signature, and whether the signature holds."""

    signed: bool
    fingerprint: str | None = None
    valid: bool = False
    reason: str = ""

    def to_json(self) -> dict[str, object]:
        return {"signed": self.signed, "fingerprint": self.fingerprint, "valid": self.valid,
                "reason": self.reason}


def check_signature(record: Signer | None, signature: bytes | None, prefix_digest: bytes
                    ) -> SignatureCheck:
    """Verify ``signature`` against the header's ``signer`` record and the prefix digest."""
    if record is None:
        if signature is not None:
            return SignatureCheck(False, None, False, "a signature tensor without a signer")
        return SignatureCheck(False)
    fp = record.fingerprint
    if signature is None:
        return SignatureCheck(True, fp, False, "the signature tensor is missing or misplaced")
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    try:
        public = Ed25519PublicKey.from_public_bytes(bytes.fromhex(record.public_key))
    except ValueError:
        return SignatureCheck(True, fp, False, "the signer's public key is malformed")
    if fingerprint(public) != fp:
        return SignatureCheck(True, fp, False, "the fingerprint does not match the public key")
    try:
        public.verify(signature, DOMAIN + prefix_digest)
    except InvalidSignature:
        return SignatureCheck(True, fp, False, "the signature does not match the file's bytes")
    return SignatureCheck(True, fp, True)


def require_valid(where: str, check: SignatureCheck) -> None:
    """A signed file whose signature fails is refused, roster or not: it was changed."""
    if check.signed and not check.valid:
        raise TrustError(f"{where}: signature check failed: {check.reason}", "bad-signature")
    if not check.signed and check.reason:
        raise TrustError(f"{where}: {check.reason}", "malformed")
