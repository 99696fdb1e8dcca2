"""`fedrc status` and the status page the cloud's runner writes: watching a federation."""

from __future__ import annotations

from typing import Annotated

import typer

from ..files import storage
from ..files.storage import PathOrURL
from .common import LOC, FedArg, JsonOpt, TrustedKeysOpt, emit, roster_from


def write_status_page(fed: PathOrURL, when: float,
                      failing: tuple[int, float, str, str] | None = None) -> None:
    """The status page into FED/status/ (the cloud's to write); ``failing``: the banner of
    a step that keeps failing."""
    from ..federation.page import render, write
    from ..federation.status import federation_status

    write(storage.join(storage.location(fed), "status"),
          render(federation_status(fed), when, "the cloud's step (fedrc cloud run)",
                 failing))


def status(
    fed: FedArg,
    trusted_keys: TrustedKeysOpt = None,
    html_dir: Annotated[PathOrURL | None, typer.Option(
        "--html", **LOC, help="Also write the status page: DIR/index.html and its "
                              "pictures (static, offline, no script).")] = None,
    as_json: JsonOpt = False,
) -> None:
    """The federation at a glance: its rules and whom it trusts, the current round, per
    round the global's sha256, each edge's status (merged, refused, late, pending) and
    weight, and every foreign object its readers ignored. With --trusted-keys, a manifest
    that is not the cloud's is refused, as the edges refuse it."""
    import time

    from ..federation.page import render, write
    from ..federation.status import federation_status, status_lines

    doc = federation_status(fed, roster_from(trusted_keys))
    if html_dir is not None:
        write(storage.location(html_dir), render(doc, time.time(), "fedrc status"))
    emit(doc, as_json, "\n".join(status_lines(doc)))
