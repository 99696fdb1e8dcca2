"""`fedrc cloud policy`: what each party of a federation may do at its store."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ..errors import UsageError
from .common import LOCAL, FedArg, JsonOpt, emit, roster_from


def cloud_policy(
    fed: FedArg,
    trusted_keys: Annotated[Path, typer.Option("--trusted-keys", **LOCAL, help="The "
                                               "federation's roster (the cloud and every "
                                               "edge).")],
    principal: Annotated[list[str] | None, typer.Option(
        "--principal", help="ID=ARN: the AWS principal of a party (repeatable; default "
                            "arn:aws:iam::ACCOUNT-ID:user/fedrc-ID).")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Print what each party may do at the store: for s3:// the bucket policy (one
    statement per principal) and each principal's IAM policy, where the cloud writes
    everything and edge ID writes only its own contributions; for a folder, the owner and
    mode of each folder. Apply them with your store's tools."""
    from ..cloud.store_policy import store_policy

    principals = {}
    for item in principal or []:
        ident, sep, arn = item.partition("=")
        if not sep or not ident or not arn:
            raise UsageError(f"--principal {item!r}: expected ID=ARN")
        principals[ident] = arn
    roster = roster_from(trusted_keys)
    assert roster is not None
    policy = store_policy(str(fed), sorted(roster.fingerprints), principals)
    if as_json or policy.bucket_policy is not None:
        emit(policy.to_json(), True, "")
        return
    emit(policy.to_json(), False, "\n".join(
        f"{r['path']:<60} owner {r['owner']:<16} mode {r['mode']}  # {r['why']}"
        for r in policy.folders))
