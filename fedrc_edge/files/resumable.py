"""Uploads that resume: an output to a store spills into a local folder and journals its
multipart upload there (its id and every part's ETag), so that an upload interrupted by a
kill or an outage resumes at the next run from the parts the store holds, not from byte
0 (formats/storage.md §3). The edge's runner uses it for its contribution."""

from __future__ import annotations

import contextvars
import hashlib
import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .backends import filesystem

MAX_JOURNAL = 1 << 20  # bytes of an upload journal read back


def read_journal(path: Path) -> dict[str, Any] | None:
    """An upload journal's JSON object (``url``, ``upload_id``, ``token``, ``size``,
    ``part_bytes``, ``parts``), or None when it is absent or unreadable."""
    try:
        doc = json.loads(path.read_bytes()[:MAX_JOURNAL])
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and isinstance(doc.get("url"), str) \
        and isinstance(doc.get("upload_id"), str) else None


@dataclass(frozen=True)
class PendingUpload:
    """An output's spill file and upload journal in a resumable-uploads folder."""

    url: str
    spill: Path
    journal: Path

    def exists(self) -> bool:
        return self.spill.is_file() and self.journal.is_file()

    def discard(self) -> None:
        """Abort the upload the journal names (best effort) and remove both files."""
        doc = read_journal(self.journal)
        if doc is not None:
            try:
                fs, path = filesystem(self.url)
                bucket, key, _ = fs.split_path(path)
                fs.call_s3("abort_multipart_upload", Bucket=bucket, Key=key,
                           UploadId=doc["upload_id"])
            except OSError:
                pass
        self.journal.unlink(missing_ok=True)
        self.spill.unlink(missing_ok=True)


@dataclass(frozen=True)
class ResumeFolder:
    """Where outputs to a store keep their spill files and upload journals so that an
    interrupted upload resumes from the parts the store holds (a local folder)."""

    folder: Path

    def pending(self, url: str) -> PendingUpload:
        self.folder.mkdir(parents=True, exist_ok=True)
        stem = hashlib.sha256(url.encode()).hexdigest()[:32]
        return PendingUpload(url, self.folder / f"{stem}.spill",
                             self.folder / f"{stem}.upload.json")

    def all_pending(self) -> list[PendingUpload]:
        """Every upload left pending here (its journal names its object)."""
        out = []
        for j in sorted(self.folder.glob("*.upload.json")) if self.folder.is_dir() else []:
            doc = read_journal(j)
            if doc is None:
                j.unlink(missing_ok=True)
                continue
            out.append(self.pending(doc["url"]))
        return out


CURRENT_FOLDER: contextvars.ContextVar[ResumeFolder | None] = contextvars.ContextVar(
    "fedrc_resume_uploads", default=None)


@contextmanager
def resumable_uploads(folder: Path) -> Iterator[ResumeFolder]:
    """Within the block, every output to a store spills into ``folder`` and journals its
    multipart upload there, so that an upload interrupted (the process killed, the store
    out past the retries) resumes from its parts (the edge's runner, for its
    contribution)."""
    where = ResumeFolder(folder)
    token = CURRENT_FOLDER.set(where)
    try:
        yield where
    finally:
        CURRENT_FOLDER.reset(token)
