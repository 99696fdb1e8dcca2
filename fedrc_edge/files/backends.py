"""The object stores' fsspec backends: the storage options every store of this process
(and of the workers it starts, through ``FEDRC_STORAGE_OPTIONS``) is opened with, one
filesystem per scheme, options and process, and which errors are a store's."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from functools import lru_cache
from typing import Any

from ..errors import FedrcError, UsageError

OPTIONS_ENV = "FEDRC_STORAGE_OPTIONS"
# botocore's standard retry mode (exponential backoff with full jitter, at most 20 s a
# wait) for every S3 request, unless the storage options give ``config_kwargs.retries``:
# 8 attempts in all, inside s3fs's own loop of 5 (formats/federation.md §9)
S3_RETRIES = {"mode": "standard", "max_attempts": 8}
# the standard variables that set botocore's retries: where one is set, it decides
RETRY_ENV = ("AWS_MAX_ATTEMPTS", "AWS_RETRY_MODE")


def configure(options: Mapping[str, Any]) -> None:
    """Storage options for every store this process (and the workers it starts) opens."""
    os.environ[OPTIONS_ENV] = json.dumps(dict(options), sort_keys=True)


def options() -> dict[str, Any]:
    """The configured storage options (empty unless :func:`configure` or the environment
    set them)."""
    text = os.environ.get(OPTIONS_ENV)
    if not text:
        return {}
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise FedrcError(f"{OPTIONS_ENV} is not a JSON object ({exc})") from exc
    if not isinstance(doc, dict):
        raise FedrcError(f"{OPTIONS_ENV} is not a JSON object")
    return doc


def _strip(url: str) -> str:
    import fsspec

    scheme = url.partition("://")[0]
    cls = fsspec.get_filesystem_class(scheme)
    return str(cls._strip_protocol(url))


# the standard variables a store's client reads when it is made: a filesystem made before
# one of them changed (a long-lived process, a test with another server) is not reused
CLIENT_ENV = ("AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3", "AWS_ACCESS_KEY_ID",
              "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_PROFILE", "AWS_DEFAULT_REGION",
              *RETRY_ENV)


@lru_cache(maxsize=16)
def _filesystem(scheme: str, options_text: str, env: tuple[str | None, ...], pid: int
                ) -> Any:
    try:
        import fsspec
    except ImportError as exc:  # pragma: no cover - fsspec is a core dependency
        raise FedrcError("object stores need fsspec (pip install fsspec)") from exc
    try:
        cls = fsspec.get_filesystem_class(scheme)
    except (ImportError, ValueError) as exc:
        extra = " (pip install 'fedrc-edge[s3]')" if scheme in ("s3", "s3a") else ""
        raise FedrcError(f"{scheme}:// URLs need a storage backend that is not installed"
                         f"{extra}: {exc}") from exc
    opts = options()
    if scheme in ("s3", "s3a") and "session" not in opts:
        opts["session"] = _aws_session()
    if scheme in ("s3", "s3a") and not any(os.environ.get(k) for k in RETRY_ENV):
        config = dict(opts.get("config_kwargs") or {})
        config.setdefault("retries", dict(S3_RETRIES))
        opts["config_kwargs"] = config
    try:
        fs = cls(**opts, skip_instance_cache=True)
        if scheme in ("s3", "s3a"):
            fs.connect()  # makes the client from the options now (no request is sent)
    except (TypeError, ValueError) as exc:  # an option of the wrong kind or name
        given = ", ".join(sorted(k for k in opts if k != "session")) or "none"
        raise UsageError(f"the {scheme}:// backend refuses the storage options ({given}): "
                         f"{type(exc).__name__}: {str(exc)[:200]}") from exc
    return fs


@lru_cache(maxsize=1)
def _aws_session() -> Any:
    """One botocore session for every S3 filesystem of this process and of the workers it
    forks: a session holds only configuration and the parsed service models (no sockets,
    no event loop), and parsing those again cost each worker a tenth of a second."""
    from aiobotocore.session import AioSession

    return AioSession()


def filesystem(url: str) -> tuple[Any, str]:
    """The fsspec filesystem for ``url`` (with the configured options) and the path inside
    it. One per process and options: a forked worker must not reuse its parent's event
    loop."""
    return _filesystem(url.partition("://")[0].lower(), os.environ.get(OPTIONS_ENV, ""),
                       tuple(os.environ.get(k) for k in CLIENT_ENV), os.getpid()), _strip(url)


BACKEND_MODULES = ("botocore", "aiobotocore", "aiohttp", "s3fs", "fsspec", "gcsfs", "google",
                   "adlfs", "azure", "urllib3", "requests")


def backend_error(exc: BaseException) -> str | None:
    """A one-line description when ``exc`` came from an object store's client library (no
    credentials, endpoint unreachable, access denied, ...); None for anything else."""
    module = type(exc).__module__ or ""
    if module.split(".")[0] not in BACKEND_MODULES:
        return None
    text = " ".join(str(exc).split()) or type(exc).__name__
    return f"object store: {type(exc).__name__}: {text}"
