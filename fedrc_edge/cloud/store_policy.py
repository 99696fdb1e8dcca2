"""Least privilege at the store (`fedrc cloud policy`): what each party of a federation may
do to its folder or bucket, as the policies a store enforces (formats/federation.md §8).

Seals and signatures make every object attributable, so a hostile writer can never make a
reader act on its objects; what they cannot stop is a writer *deleting or replacing* an
object it has no right to. That is the store's job: the cloud writes everything, edge ID
writes only ``rounds/*/edges/ENC(ID)/*`` (its own contributions), and everyone reads. Pure:
builds documents, touches nothing.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from ..errors import UsageError
from ..files.storage import encode_id
from ..formats.signing import CLOUD_ID

POLICY_VERSION = "2012-10-17"


@dataclass(frozen=True)
class StorePolicy:
    """The policy documents of one federation: for a bucket, the bucket policy (one
    statement per principal) and each principal's IAM policy; for a folder, the owner and
    mode of each folder."""

    federation: str
    bucket_policy: Mapping[str, Any] | None
    iam: Mapping[str, Mapping[str, Any]]
    folders: Sequence[Mapping[str, str]]

    def to_json(self) -> dict[str, object]:
        return {"federation": self.federation, "bucket_policy": self.bucket_policy,
                "iam": {k: dict(v) for k, v in self.iam.items()},
                "folders": [dict(f) for f in self.folders]}


def default_principal(ident: str) -> str:
    """The ARN a principal gets unless ``--principal ID=ARN`` names it (a placeholder
    account to replace)."""
    return f"arn:aws:iam::ACCOUNT-ID:user/fedrc-{encode_id(ident)}"


def store_policy(fed: str, ids: Sequence[str], principals: Mapping[str, str]
                 ) -> StorePolicy:
    """The policies of the federation at ``fed`` for the roster's ``ids`` (``cloud`` and
    every edge): S3 documents for an ``s3://`` URL, the folder layout otherwise."""
    if CLOUD_ID not in ids:
        raise UsageError(f"the roster has no {CLOUD_ID!r} key; a federation's roster names "
                         "the cloud and every edge")
    unknown = sorted(set(principals) - set(ids))
    if unknown:
        raise UsageError(f"--principal names {', '.join(map(repr, unknown))}, not on the "
                         "roster")
    edges = sorted(i for i in ids if i != CLOUD_ID)
    if not fed.startswith(("s3://", "s3a://")):
        return StorePolicy(fed, None, {}, _folders(fed, edges))
    bucket, _, prefix = fed.partition("://")[2].partition("/")
    prefix = prefix.strip("/")
    root = f"arn:aws:s3:::{bucket}" + (f"/{prefix}" if prefix else "")
    arn = {i: principals.get(i, default_principal(i)) for i in ids}
    iam = {CLOUD_ID: _iam(bucket, prefix, [f"{root}/*"], delete=True)}
    statements = [{"Sid": "FedrcCloudWritesEverything", "Effect": "Allow",
                   "Principal": {"AWS": arn[CLOUD_ID]},
                   "Action": ["s3:GetObject", "s3:PutObject", "s3:DeleteObject",
                              "s3:AbortMultipartUpload"], "Resource": f"{root}/*"}]
    for e in edges:
        own = _own(root, e)
        iam[e] = _iam(bucket, prefix, [own], delete=False)
        statements.append({"Sid": f"FedrcEdge{len(statements)}WritesOnlyItsOwn",
                           "Effect": "Deny", "Principal": {"AWS": arn[e]},
                           "Action": ["s3:PutObject", "s3:DeleteObject"],
                           "NotResource": own})
    return StorePolicy(fed, {"Version": POLICY_VERSION, "Statement": statements}, iam, [])


def _own(root: str, edge: str) -> str:
    """The only objects edge ``edge`` writes: its contributions, in its folder of every
    round (a reader takes only files directly in that folder, so nothing the pattern's
    inner ``*`` also admits is ever read as another's)."""
    return f"{root}/rounds/*/edges/{encode_id(edge)}/*"


def _iam(bucket: str, prefix: str, writes: list[str], delete: bool) -> dict[str, Any]:
    """A principal's identity policy: list and read the federation, write ``writes``."""
    root = f"arn:aws:s3:::{bucket}" + (f"/{prefix}" if prefix else "")
    actions = ["s3:PutObject", "s3:AbortMultipartUpload"] + (["s3:DeleteObject"] if delete
                                                             else [])
    listing: dict[str, Any] = {"Effect": "Allow", "Action": "s3:ListBucket",
                               "Resource": f"arn:aws:s3:::{bucket}"}
    if prefix:
        listing["Condition"] = {"StringLike": {"s3:prefix": [f"{prefix}/*", prefix]}}
    return {"Version": POLICY_VERSION, "Statement": [
        listing,
        {"Effect": "Allow", "Action": "s3:GetObject", "Resource": f"{root}/*"},
        {"Effect": "Allow", "Action": actions, "Resource": writes}]}


def _folders(fed: str, edges: list[str]) -> list[dict[str, str]]:
    """A shared folder: the cloud's user owns everything; edge ID's user owns only its
    folder of each round, made for it before the round opens (the runners do not chown:
    as root, ``install -d -o UID -m 0755 DIR`` for each edge and round)."""
    rows = [{"path": f"{fed}/", "owner": CLOUD_ID, "mode": "0755",
             "why": "the cloud writes the manifest, CURRENT, globals, records, refusals"},
            {"path": f"{fed}/rounds/RRRRRR/edges/", "owner": CLOUD_ID, "mode": "0755",
             "why": "no edge may create another's folder"}]
    rows += [{"path": f"{fed}/rounds/RRRRRR/edges/{encode_id(e)}/", "owner": e,
              "mode": "0755", "why": f"only {e} writes its contributions"} for e in edges]
    return rows
