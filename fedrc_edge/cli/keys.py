"""`keys new | show`: Ed25519 keys for signing checkpoints."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import (
    LOCAL,
    LOCALS,
    ForceOpt,
    JsonOpt,
    emit,
)

keys_app = typer.Typer(no_args_is_help=True, help="Ed25519 keys for signing checkpoints.",
                       context_settings={"help_option_names": ["-h", "--help"]})


@keys_app.command("new")
def keys_new(
    out: Annotated[Path, typer.Option("--out", **LOCAL, help="DIR/NAME: writes NAME.key (private, "
                                                    "mode 0600) and NAME.pub.")],
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Make a key pair: the private key signs (--sign-key); the public key goes into the
    other side's roster (--trusted-keys)."""
    from ..formats.signing import new_key_pair

    key, pub, fp = new_key_pair(out, force)
    emit({"private": str(key), "public": str(pub), "fingerprint": f"sha256:{fp}"}, as_json,
         f"wrote {key} (private, keep it secret) and {pub}\nfingerprint sha256:{fp}")


@keys_app.command("show")
def keys_show(
    file: Annotated[Path, typer.Argument(**LOCALS, help="A .pub or .key file.")],
    as_json: JsonOpt = False,
) -> None:
    """Print a key's fingerprint (what `inspect` shows for a signed checkpoint)."""
    from ..formats.signing import fingerprint, load_public_key

    fp = fingerprint(load_public_key(file))
    emit({"path": str(file), "fingerprint": f"sha256:{fp}"}, as_json, f"sha256:{fp}  {file}")
