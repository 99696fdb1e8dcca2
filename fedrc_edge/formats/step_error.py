"""Work after a round's merge that failed without blocking the round (its evaluation, the
status page, the metrics file) or a runner step that failed: a machine-readable kind and
the one-line message (formats/federation.md §3, §9)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..errors import FedrcError

STEP_ERROR_KINDS = ("bad-input", "store", "out-of-memory", "disk-full", "bug")


@dataclass(frozen=True)
class StepError:
    """Work after a round's merge that failed (its evaluation, say) and did not block the
    round: a machine-readable kind (``STEP_ERROR_KINDS``) and the one-line message."""

    kind: str
    message: str

    def to_json(self) -> dict[str, object]:
        return {"kind": self.kind, "message": self.message}

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> StepError:
        kind = str(obj["kind"])
        if kind not in STEP_ERROR_KINDS:
            raise ValueError(f"eval_error: unknown kind {kind!r}")
        return cls(kind, str(obj["message"])[:1000])

    @classmethod
    def of(cls, exc: BaseException) -> StepError:
        """The kind of an exception: bad input (exit 3's), the store's, memory, a full
        disk, else a bug of ours."""
        import errno

        from ..files.backends import backend_error

        text = " ".join(str(exc).split())[:500] or type(exc).__name__
        if isinstance(exc, MemoryError):
            return cls("out-of-memory", text)
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return cls("disk-full", text)
        store = backend_error(exc)
        if store is not None:
            return cls("store", store[:500])
        if isinstance(exc, FedrcError):
            return cls("bad-input", text)
        return cls("bug", f"{type(exc).__name__}: {text}")
