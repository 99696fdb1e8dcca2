"""A local file uploaded to one S3 object whole, and proved whole before it is reported.

s3fs's buffered writer, opened with ``autocommit=False`` (the only way to complete an
upload at the end), uploads a part only when its buffer fills; its ``commit()`` completes
the multipart upload with the parts sent so far, so the last partial part of every object
over one part was dropped (a 66,496,020-byte ResNet-18 checkpoint stored as 50,331,648
bytes). This module speaks the S3 calls themselves through s3fs's client
(``call_s3``: its retries and error translation): one ``PutObject`` up to one part, else
``CreateMultipartUpload``, every part, ``CompleteMultipartUpload``; then a ``HeadObject``
checks the stored size and, where the store's ETags are MD5s, the ETag computed here from
the bytes sent. Written by hand because no library does the four things together:
create-only completion (``If-None-Match: *``), the check after it, settling a lost
response from what the store holds, and aborting on failure (boto3's transfer manager
does none of the first three).

A create-only write whose response was lost and whose retry is then refused
(``PreconditionFailed``, or ``NoSuchUpload`` for a completion that had gone through) is
settled by what the store holds: the object is ours when its size and ETag are the ones
this upload computed and it carries this write's random tag (user metadata
``fedrc-write``), else someone else wrote it first, even of the same bytes (a second
instance of the same edge racing this one is told so).
"""

from __future__ import annotations

import hashlib
import json
import re
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import FedrcError

WRITE_TAG = "fedrc-write"  # user metadata (x-amz-meta-fedrc-write): this write's random id
MIN_PART_BYTES = 5 << 20  # S3 refuses a part under 5 MiB but the last
MAX_PARTS = 10_000  # S3's limit of parts per upload
_MD5_ETAG = re.compile(r"^[0-9a-f]{32}(-[0-9]+)?$")


class _Refused(Exception):
    """A create-only commit refused (the object exists, or the upload is gone)."""


class ObjectExists(FedrcError):
    """A create-only upload found an object of that name that is not this upload's."""


@dataclass(frozen=True)
class Uploaded:
    """What the store holds after an upload: the object's size and ETag (quotes off)."""

    size: int
    etag: str


@dataclass
class _Sent:
    """What was sent: each part's MD5 (binary), as one ``PutObject`` or as parts."""

    md5s: list[bytes]
    multipart: bool

    def etag(self) -> str:
        """The ETag an S3 store reports for these bytes: the MD5 of a single put, the MD5
        of the parts' MD5s and their count for a multipart upload."""
        if not self.multipart:
            return self.md5s[0].hex()
        return f"{hashlib.md5(b''.join(self.md5s)).hexdigest()}-{len(self.md5s)}"


def _failed(method: str, exc: BaseException) -> OSError:
    """A request that failed past the client's retries, naming the S3 request and the
    store's answer (its error code and message)."""
    request = "".join(w.title() for w in method.split("_"))
    cause: Any = exc if getattr(exc, "response", None) else exc.__cause__
    error = (getattr(cause, "response", None) or {}).get("Error", {})
    answer = f"{error.get('Code')}: {error.get('Message')}" if error.get("Code") else \
        " ".join(str(exc).split())
    return OSError(f"{request} failed after the client's retries: {answer}")


def _strip(etag: object) -> str:
    return str(etag or "").strip('"').lower()


class S3Upload:
    """One local file to one object. ``part_bytes``: the multipart part size (S3 needs at
    least 5 MiB; files up to one part go as one ``PutObject``); ``create_only``: complete
    only where no object of that name exists (``If-None-Match: *``)."""

    def __init__(self, fs: Any, path: str, local: Path | bytes, part_bytes: int,
                 create_only: bool, journal: Path | None = None) -> None:
        """``local``: the file to upload, or a small object's bytes (one put);
        ``journal``: where a multipart upload records its id and every part's ETag as it
        goes, so that an upload interrupted (the process killed, the link down past the
        retries) resumes from the parts the store holds instead of from byte 0; it is
        left open for that, and removed once the object is written."""
        if part_bytes < MIN_PART_BYTES:
            raise ValueError(f"part_bytes must be at least {MIN_PART_BYTES}")
        self.fs = fs
        self.bucket, self.key, _ = fs.split_path(path)
        self.url = f"s3://{self.bucket}/{self.key}"
        self.local = local
        self.create_only = create_only
        self.token = secrets.token_hex(16)
        self.journal = journal
        self.parts_sent = 0  # parts uploaded by this run (a resumed one skips the rest)
        self.size = len(local) if isinstance(local, bytes) else local.stat().st_size
        # the part size grows where 10,000 parts would not hold the file
        self.part_bytes = max(part_bytes, -(-self.size // MAX_PARTS))

    def _call(self, method: str, **kwargs: Any) -> Any:
        try:
            return self.fs.call_s3(method, Bucket=self.bucket, Key=self.key, **kwargs)
        except (FileNotFoundError, FileExistsError):
            raise
        except OSError as exc:
            raise _failed(method, exc) from exc

    def _tag(self) -> dict[str, str]:
        """User metadata naming this write: what tells its object from another writer's
        of the same bytes when a lost response is settled."""
        return {WRITE_TAG: self.token}

    def _match(self) -> dict[str, str]:
        return {"IfNoneMatch": "*"} if self.create_only else {}

    def _commit(self, method: str, **kwargs: Any) -> None:
        """The request that makes the object appear (a put, or the completion), create-only
        unless forced, through botocore (its retries); a refusal is :class:`_Refused`, for
        the caller to settle from what the store holds."""
        from botocore.exceptions import ClientError
        from fsspec.asyn import sync
        from s3fs.errors import translate_boto_error

        call = getattr(self.fs.s3, method)
        try:
            sync(self.fs.loop, call, Bucket=self.bucket, Key=self.key, **kwargs,
                 **self._match())
        except ClientError as exc:
            response = getattr(exc, "response", {}) or {}
            code = response.get("Error", {}).get("Code")
            if code in ("PreconditionFailed", "NoSuchUpload", "ConditionalRequestConflict"):
                raise _Refused(code) from exc
            raise _failed(method, translate_boto_error(exc)) from exc
        except OSError as exc:
            raise _failed(method, exc) from exc

    def run(self) -> Uploaded:
        """Upload, then check what the store holds; an upload that fails is aborted."""
        try:
            if self.size <= self.part_bytes:
                sent = self._put()
            else:
                sent = self._multipart()
        except FileExistsError as exc:
            raise ObjectExists(f"{self.url} exists (written by someone else meanwhile); "
                               "pass --force to overwrite it") from exc
        return self._check(sent)

    def _put(self) -> _Sent:
        data = self.local if isinstance(self.local, bytes) else self.local.read_bytes()
        sent = _Sent([hashlib.md5(data).digest()], multipart=False)
        try:
            self._commit("put_object", Body=data, Metadata=self._tag())
        except _Refused:
            if not self._is_ours(sent):
                raise FileExistsError(self.url) from None
        return sent

    def _multipart(self) -> _Sent:
        assert isinstance(self.local, Path)
        resumed = self._resume()
        if resumed is not None:
            upload_id, held = resumed
        else:
            upload_id = self._call("create_multipart_upload", Metadata=self._tag())["UploadId"]
            held = {}
        sent = _Sent([], multipart=True)
        total = 0
        parts: list[dict[str, Any]] = []
        try:
            self._record(upload_id, [{"PartNumber": n, "ETag": e}
                                     for n, e in sorted(held.items())])
            with open(self.local, "rb") as fh:
                number = 1
                while data := fh.read(self.part_bytes):
                    md5 = hashlib.md5(data).digest()
                    etag = held.get(number)
                    if etag is None or _strip(etag) != md5.hex():
                        etag = self._part(upload_id, number, data, md5)
                    sent.md5s.append(md5)
                    parts.append({"PartNumber": number, "ETag": etag})
                    self._record(upload_id, parts)
                    total += len(data)
                    number += 1
            if total != self.size:
                raise FedrcError(f"{self.local}: changed size while it was uploaded")
            try:
                self._commit("complete_multipart_upload", UploadId=upload_id,
                             MultipartUpload={"Parts": parts})
            except _Refused:
                # refused, or the upload is gone because a lost response had completed it:
                # a refused upload is still open and is aborted either way
                self._abort(upload_id)
                if not self._is_ours(sent):
                    raise FileExistsError(self.url) from None
        except BaseException as exc:
            if self.journal is None or isinstance(exc, FileExistsError | FedrcError):
                self._abort(upload_id)
                self._forget()
            raise  # with a journal, a failure of the transport leaves it to resume
        self._forget()
        self._abort_orphans()
        return sent

    def _part(self, upload_id: str, number: int, data: bytes, md5: bytes) -> str:
        got = self._call("upload_part", UploadId=upload_id, PartNumber=number, Body=data)
        self.parts_sent += 1
        etag = _strip(got.get("ETag"))
        if _MD5_ETAG.match(etag) and etag != md5.hex():
            raise FedrcError(f"{self.url}: the store holds part {number} as ETag {etag}, "
                             f"not the MD5 of the bytes sent ({md5.hex()})")
        return str(got["ETag"])

    def _record(self, upload_id: str, parts: list[dict[str, Any]]) -> None:
        """The journal: this upload and the parts the store acknowledged so far."""
        if self.journal is None:
            return
        from .atomic import AtomicFile, write_all

        doc = {"url": self.url, "upload_id": upload_id, "token": self.token,
               "size": self.size, "part_bytes": self.part_bytes,
               "parts": {str(p["PartNumber"]): p["ETag"] for p in parts}}
        write_all(AtomicFile(self.journal, force=True), json.dumps(doc).encode())

    def _forget(self) -> None:
        if self.journal is not None:
            self.journal.unlink(missing_ok=True)

    def _resume(self) -> tuple[str, dict[int, str]] | None:
        """The upload a journal names and the parts the store still holds of it, when the
        journal is this upload's (same object, size and part size) and the upload is open;
        else None (a stale journal's upload is aborted). Each part is checked against the
        local file as it is read (its MD5 against the ETag)."""
        from .resumable import read_journal

        doc = read_journal(self.journal) if self.journal is not None else None
        if doc is None:
            self._forget()
            return None
        try:
            same = (doc["url"] == self.url and doc["size"] == self.size
                    and doc["part_bytes"] == self.part_bytes)
            upload_id = str(doc["upload_id"])
            recorded = {int(k): str(v) for k, v in doc["parts"].items()}
            token = str(doc["token"])
        except (ValueError, KeyError, TypeError, AttributeError):
            self._forget()
            return None
        if not same:
            self._abort(upload_id)
            self._forget()
            return None
        try:
            listed = self._call("list_parts", UploadId=upload_id)
        except (FileNotFoundError, OSError):
            self._forget()
            return None
        stored = {int(p["PartNumber"]): str(p["ETag"]) for p in listed.get("Parts", [])}
        self.token = token  # the object's tag is the first try's
        return upload_id, {n: e for n, e in recorded.items() if stored.get(n) == e}

    def _abort_orphans(self) -> None:
        """Abort every upload still open under this key once the object is written: a
        ``CreateMultipartUpload`` whose response was lost opened one this writer never
        learnt the id of (and a racing writer's upload could only be refused now). Open
        uploads are billed storage; none is left once a write completes."""
        try:
            listed = self.fs.call_s3("list_multipart_uploads", Bucket=self.bucket,
                                     Prefix=self.key)
        except OSError:
            return  # best effort: the write itself succeeded
        for u in listed.get("Uploads", []):
            if u.get("Key") == self.key:
                self._abort(str(u["UploadId"]))

    def _abort(self, upload_id: str) -> None:
        """Abort after a failure; the store failing again here is not reported (the first
        failure is), and an upload already completed is no longer open."""
        try:
            self._call("abort_multipart_upload", UploadId=upload_id)
        except OSError:
            pass

    def _head(self) -> dict[str, Any] | None:
        self.fs.invalidate_cache(f"{self.bucket}/{self.key}")
        try:
            head: dict[str, Any] = self._call("head_object")
        except FileNotFoundError:
            return None
        return head

    def _is_ours(self, sent: _Sent) -> bool:
        """Whether the object of that name is this write's: its tag, size and MD5 ETag."""
        head = self._head()
        if head is None or int(head.get("ContentLength", -1)) != self.size:
            return False
        tag = {str(k).lower(): v for k, v in (head.get("Metadata") or {}).items()}
        return tag.get(WRITE_TAG) == self.token and _strip(head.get("ETag")) == sent.etag()

    def _check(self, sent: _Sent) -> Uploaded:
        """The stored object's size against the file's, and its ETag against the one
        computed from the bytes sent where the store's ETags are MD5s."""
        head = self._head()
        if head is None:
            raise FedrcError(f"{self.url}: the store reports no object after the upload")
        size = int(head.get("ContentLength", -1))
        etag = _strip(head.get("ETag"))
        want = sent.etag()
        if size != self.size or (_MD5_ETAG.match(etag) and etag != want):
            try:  # never leave a wrong object published under the output's name
                self._call("delete_object")
            except OSError:
                pass
            raise FedrcError(f"{self.url}: the store holds {size} bytes (ETag {etag}), not "
                             f"the {self.size} bytes uploaded (ETag {want})")
        self.fs.invalidate_cache(f"{self.bucket}/{self.key}")
        return Uploaded(size, etag)
