"""Where logs, checkpoints and state live: a local path or an fsspec URL (``s3://``, ``gs://``,
``file://``, ...), behind one small set of operations (formats/storage.md).

A location is a :class:`pathlib.Path` for local files and a ``str`` URL for an object
store; ``file://`` URLs become paths. Reading an object streams it with range requests
(:class:`Source`, memory bounded by two read blocks); writing one goes to a local spill file
first and is uploaded only when complete (:class:`RemoteOutput`): a multipart upload that
is completed at the end, with ``If-None-Match: *`` unless ``--force``, and aborted on any
failure. Storage options (endpoint, profile, anything the fsspec backend takes) come from
the backend's own standard places (``AWS_*`` variables, profiles) and from
``backends.configure`` (``fedrc --storage-option KEY=VALUE``), which also hands them to
worker processes through ``FEDRC_STORAGE_OPTIONS``.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import posixpath
import tempfile
import threading
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from ..errors import FedrcError, UsageError
from .atomic import HASH_CHUNK, AtomicFile, write_all
from .backends import filesystem
from .resumable import CURRENT_FOLDER

Location = str | Path  # a local path, or an fsspec URL (a str with a scheme)
READ_BLOCK = 16 << 20  # bytes fetched per range request when streaming
READ_BLOCKS = 2  # blocks held per streamed object: the one being read and the next
PEEK_BLOCK = 256 << 10  # bytes per range request for a reader that only peeks
PART_BYTES = 16 << 20  # multipart upload part size (S3 needs >= 5 MiB)


class PathOrURL(str):
    """A command-line argument naming a local path or a URL (kept as typed; see
    :func:`location`)."""


def is_url(text: str | Path) -> bool:
    """Whether ``text`` names an object in a store rather than a local path."""
    if isinstance(text, Path):
        return False
    scheme, sep, _ = text.partition("://")
    return bool(sep) and scheme.replace("+", "").replace("-", "").replace(".", "").isalnum() \
        and scheme.lower() != "file"


# Object stores this tool reads and writes through fsspec: S3 (tested against a real S3
# server) and the other stores whose fsspec backends have the same object semantics
# (whole-object writes, ranged reads, ETags). Other fsspec schemes (memory://, local://,
# ftp://, github://, ...) are refused as typed: their files do not behave as objects, or
# need arguments a URL cannot carry.
STORE_SCHEMES = ("s3", "s3a", "gs", "gcs", "az", "abfs", "abfss")


def location(text: str | Path) -> Location:
    """A location from a user's argument: URLs stay strings, ``file://`` and paths become
    paths; a URL of a scheme this tool does not store to is refused (exit 2)."""
    if isinstance(text, Path):
        return text
    if text.startswith("file://"):
        return Path(urllib.parse.unquote(text[len("file://"):]))
    if not is_url(text):
        return Path(text)
    scheme = text.partition("://")[0]
    if scheme not in STORE_SCHEMES:
        hint = (f"; schemes are lowercase: {scheme.lower()}://" if scheme.lower() in
                STORE_SCHEMES else f"; use a local path, file://, or one of "
                f"{', '.join(s + '://' for s in STORE_SCHEMES)}")
        raise UsageError(f"{text[:200]}: {scheme}:// is not a storage this tool reads or "
                         f"writes{hint}")
    return text


def local_path(loc: Location) -> Path | None:
    """The local path a location names, or None for an object in a store: the one place
    that tells the two apart (no caller asks what type a location is)."""
    return loc if isinstance(loc, Path) else None


MAX_NAME = 200  # characters of an encoded id in a file name


def encode_id(ident: str) -> str:
    """An injective, filesystem-safe name for an id: percent-encoding (``%`` itself
    escaped), or for very long ids ``%~`` and their sha256 (percent-encoding never writes
    ``%~``)."""
    enc = urllib.parse.quote(ident, safe="")
    if enc in (".", "..") or len(enc) > MAX_NAME:
        return "%~" + hashlib.sha256(ident.encode("utf-8", "surrogatepass")).hexdigest()
    return enc


def join(loc: Location, *names: str) -> Location:
    """``loc`` / names, for a path or a URL."""
    loc = location(loc)
    if isinstance(loc, Path):
        return loc.joinpath(*names)
    return posixpath.join(loc.rstrip("/"), *names)


def name(loc: Location) -> str:
    """The last component (a file's name)."""
    loc = location(loc)
    return loc.name if isinstance(loc, Path) else posixpath.basename(loc.rstrip("/"))


def parent(loc: Location) -> Location:
    """The folder holding ``loc``."""
    loc = location(loc)
    if isinstance(loc, Path):
        return loc.parent
    return posixpath.dirname(loc.rstrip("/"))


def canonical(loc: Location) -> str:
    """One spelling per location (absolute path, or the URL without trailing slash), to
    compare locations and to record them in provenance."""
    loc = location(loc)
    if isinstance(loc, Path):
        return str(loc.resolve())
    return loc.rstrip("/")


# -- facts --------------------------------------------------------------------------------

@dataclass(frozen=True)
class ObjectInfo:
    """What a store says of one object without reading it."""

    size: int
    etag: str | None  # the store's version tag (S3 ETag); None for local files
    mtime_ns: int | None  # local files only


def info(loc: Location) -> ObjectInfo | None:
    """Size and version tag of a file or object; None when there is none (or it is a
    folder)."""
    loc = location(loc)
    if isinstance(loc, Path):
        try:
            st = loc.stat()
        except OSError:
            return None
        import stat

        return ObjectInfo(st.st_size, None, st.st_mtime_ns) if stat.S_ISREG(st.st_mode) \
            else None
    fs, path = filesystem(loc)
    fs.invalidate_cache(path)  # a listing cached earlier may predate a new version
    try:
        doc = fs.info(path)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise FedrcError(f"{loc}: {exc}") from exc
    if doc.get("type") != "file":
        return None
    etag = doc.get("ETag") or doc.get("etag") or doc.get("md5Hash")
    return ObjectInfo(int(doc["size"]), None if etag is None else str(etag).strip('"'), None)


def is_file(loc: Location) -> bool:
    """Whether ``loc`` is a file (an object, for a URL)."""
    return info(loc) is not None


def is_dir(loc: Location) -> bool:
    """A local folder, or a prefix with at least one object under it."""
    loc = location(loc)
    if isinstance(loc, Path):
        return loc.is_dir()
    fs, path = filesystem(loc)
    fs.invalidate_cache(path)
    try:
        return bool(fs.isdir(path))
    except OSError as exc:
        raise FedrcError(f"{loc}: {exc}") from exc


def exists(loc: Location) -> bool:
    """Whether ``loc`` is a file or a folder (an object or a prefix with objects)."""
    return is_file(loc) or is_dir(loc)


def find(loc: str, suffix: str) -> list[Location]:
    """Every object under a prefix whose name ends with ``suffix``, sorted (object stores
    have no links, so each object is listed once)."""
    fs, path = filesystem(loc)
    scheme = loc.partition("://")[0]
    fs.invalidate_cache(path)  # objects written elsewhere since a listing was cached
    try:
        found = fs.find(path)
    except OSError as exc:
        raise FedrcError(f"{loc}: {exc}") from exc
    return sorted(f"{scheme}://{p}" for p in found if str(p).endswith(suffix))


@dataclass(frozen=True)
class Listed:
    """One file under a listed folder: where it is, its path below the folder (``/``
    between parts), and its size as the listing reports it."""

    loc: Location
    rel: str
    size: int


def listing(folder: Location) -> list[Listed]:
    """Every file under ``folder`` at any depth, sorted by ``rel``, from one listing (one
    paged request on a store, 1,000 names a page on S3; a walk of the folder locally); a
    writer's hidden temp files and links are left out. Nothing is read: a reader decides
    from names and sizes what it will open."""
    loc = location(folder)
    local = local_path(loc)
    out: list[Listed] = []
    if local is not None:
        if not local.is_dir():
            return []
        for dirpath, dirnames, filenames in os.walk(local):
            dirnames[:] = [d for d in dirnames if not d.startswith(".")]
            for f in filenames:
                p = Path(dirpath) / f
                if f.startswith(".") or not p.is_file() or p.is_symlink():
                    continue
                out.append(Listed(p, p.relative_to(local).as_posix(), p.stat().st_size))
        return sorted(out, key=lambda e: e.rel)
    fs, path = filesystem(str(loc))
    scheme = str(loc).partition("://")[0]
    fs.invalidate_cache(path)
    try:
        found = fs.find(path, detail=True)
    except OSError as exc:
        raise FedrcError(f"{loc}: {exc}") from exc
    root = path.rstrip("/") + "/"
    for key, doc in sorted(found.items()):
        if doc.get("type") != "file" or not key.startswith(root):
            continue
        out.append(Listed(f"{scheme}://{key}", key[len(root):], int(doc.get("size", 0))))
    return out


def subfolders(loc: Location) -> list[Location]:
    """The folders (prefixes) directly under ``loc``, sorted."""
    loc = location(loc)
    if isinstance(loc, Path):
        return sorted(p for p in loc.iterdir() if p.is_dir())
    fs, path = filesystem(loc)
    scheme = loc.partition("://")[0]
    fs.invalidate_cache(path)
    return sorted(f"{scheme}://{e['name']}" for e in fs.ls(path, detail=True)
                  if e.get("type") == "directory")


# -- reading ------------------------------------------------------------------------------

class Source:
    """One opened input: its size, positional reads (thread-safe) and a seekable stream.
    A remote object is read with range requests of ``block`` bytes, pinned
    to the version (ETag) seen at open, so a file replaced while it is read is an error,
    not a mix of two versions."""

    def __init__(self, loc: Location, block: int = READ_BLOCK, prefetch: bool = True) -> None:
        """``block``: bytes per range request; ``prefetch``: fetch the next block on a
        thread while this one is read (for streaming through an object; a reader that
        only peeks wants small blocks and no prefetch)."""
        loc = location(loc)
        self.loc = loc
        self._lock = threading.Lock()
        try:
            if isinstance(loc, Path):
                self.stream: IO[bytes] = open(loc, "rb")  # noqa: SIM115 - closed in close()
                self.size = os.fstat(self.stream.fileno()).st_size
                self.etag: str | None = None
            else:
                fs, path = filesystem(loc)
                fs.invalidate_cache(path)
                # at most READ_BLOCKS blocks held (the one being read and the next)
                remote: Any = fs.open(path, "rb", block_size=block,
                                      cache_type="background" if prefetch else "readahead",
                                      cache_options={"maxblocks": READ_BLOCKS}
                                      if prefetch else None)
                self.stream = remote
                self.size = int(remote.size)
                details = getattr(remote, "details", {}) or {}
                etag = details.get("ETag")
                self.etag = None if etag is None else str(etag).strip('"')
        except FileNotFoundError as exc:
            raise FedrcError(f"{loc}: no such file") from exc
        except IsADirectoryError as exc:
            raise FedrcError(f"{loc}: is a folder, not a file") from exc
        except OSError as exc:
            raise FedrcError(f"{loc}: cannot open: {exc.strerror or exc}") from exc

    def pread(self, n: int, offset: int) -> bytes:
        """Up to ``n`` bytes at ``offset`` (fewer only at the end of the file)."""
        if isinstance(self.loc, Path):
            return os.pread(self.stream.fileno(), n, offset)
        with self._lock:
            self.stream.seek(offset)
            try:
                return self.stream.read(n)
            except OSError as exc:
                raise FedrcError(f"{self.loc}: changed or failed while reading: {exc}"
                                 ) from exc

    def pread_into(self, view: memoryview, offset: int) -> int:
        """Read into ``view`` at ``offset``; the bytes read (fewer only at the end). A
        local file is read straight into the buffer (``preadv``: no intermediate copy)."""
        if isinstance(self.loc, Path):
            return os.preadv(self.stream.fileno(), [view], offset)
        data = self.pread(len(view), offset)
        view[: len(data)] = data
        return len(data)

    def chunks(self, end: int | None = None, piece: int = HASH_CHUNK) -> Iterator[bytes]:
        """The bytes [0, end) in order, ``piece`` bytes at a time."""
        stop = self.size if end is None else end
        pos = 0
        while pos < stop:
            data = self.pread(min(piece, stop - pos), pos)
            if not data:
                raise FedrcError(f"{self.loc}: file changed while reading")
            yield data
            pos += len(data)

    def close(self) -> None:
        """Release the file or the object's buffers."""
        self.stream.close()

    def __enter__(self) -> Source:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class DigestingReader:
    """A seekable stream that feeds its bytes, in file order, to a hash as a reader reads
    them, so that one pass over an object both decodes and hashes it. Bytes the reader
    skips or reaches out of order are read again by :meth:`finish`."""

    def __init__(self, stream: IO[bytes], digest: Any, size: int) -> None:
        self._raw = stream
        self.digest = digest
        self._size = size
        self._pos = 0
        self._done = 0  # bytes [0, _done) are hashed

    def read(self, n: int = -1) -> bytes:
        data = self._raw.read(n)
        end = self._pos + len(data)
        if self._pos <= self._done < end:
            self.digest.update(memoryview(data)[self._done - self._pos:])
            self._done = end
        self._pos = end
        return data

    def seek(self, offset: int, whence: int = 0) -> int:
        self._pos = self._raw.seek(offset, whence)
        return self._pos

    def tell(self) -> int:
        return self._pos

    def finish(self) -> None:
        """Hash the bytes the reader did not read in order, up to the end."""
        self._raw.seek(self._done)
        while self._done < self._size:
            data = self._raw.read(min(HASH_CHUNK, self._size - self._done))
            if not data:
                raise FedrcError("file changed while reading")
            self.digest.update(data)
            self._done += len(data)


def sha256(loc: Location, etag: str | None = None) -> str:
    """SHA-256 of a file's or object's bytes, streamed; with ``etag``, of that version of
    the object only (another is an error)."""
    h = hashlib.sha256()
    with Source(loc) as src:
        if etag is not None and src.etag is not None and src.etag != etag:
            raise FedrcError(f"{loc}: changed while being read (ETag {src.etag}, was {etag})")
        for data in src.chunks():
            h.update(data)
    return h.hexdigest()


def read_if_present(loc: Location, limit: int) -> bytes | None:
    """A small file's bytes in one request (a ranged GET of at most ``limit`` + 1 bytes on
    a store, no HEAD first), or None when there is none; refused past ``limit`` bytes.
    What a poller that runs every minute reads its pointers with."""
    loc = location(loc)
    local = local_path(loc)
    try:
        if local is not None:
            with open(local, "rb") as fh:
                data = fh.read(limit + 1)
        else:
            fs, path = filesystem(str(loc))
            data = fs.cat_file(path, start=0, end=limit + 1)
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        return None
    except OSError as exc:
        raise FedrcError(f"{loc}: {exc}") from exc
    if len(data) > limit:
        raise FedrcError(f"{loc}: more than the {limit} bytes allowed")
    return bytes(data)


def read_bytes(loc: Location, limit: int) -> bytes:
    """A small file's bytes; refused past ``limit`` bytes."""
    with Source(loc, prefetch=False) as src:
        if src.size > limit:
            raise FedrcError(f"{loc}: {src.size} bytes, more than the {limit} allowed")
        return b"".join(src.chunks())


# -- writing ------------------------------------------------------------------------------

class RemoteOutput(AtomicFile):
    """An output object being written: the bytes go to a local spill file (in the system
    temp folder, as large as the output), then :meth:`publish` uploads them as one
    multipart upload completed only at the end, so readers see the whole object or none.
    Without ``force`` the upload completes only if no object of that name exists
    (``If-None-Match: *``, where the store takes it; elsewhere a check just before)."""

    def __init__(self, url: str, force: bool = False, mode: int | None = None,
                 part_bytes: int = PART_BYTES) -> None:
        self._no_write_back_yet(None)  # a spill file: uploaded, not kept
        self.url = url
        self.part_bytes = part_bytes
        self.path = Path(name(url))
        self.where = url
        self.force = force
        if not force and info(url) is not None:
            raise FedrcError(f"{url} exists; pass --force to overwrite it")
        self._journal: Path | None = None
        resume = CURRENT_FOLDER.get()
        if resume is None:
            fd, tmp = tempfile.mkstemp(prefix=f".{name(url)}.", suffix=".spill")
        else:  # a spill and a journal that outlive this process, for the upload to resume
            pending = resume.pending(url)
            pending.discard()  # an earlier try's: this write replaces it
            tmp = str(pending.spill)
            fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
            self._journal = pending.journal
        self._fd = fd
        self._tmp = Path(tmp)
        self._done = False
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)

    def publish(self) -> None:
        """Upload the sealed spill file whole and check what the store holds (its size,
        and its ETag where that is an MD5); abort the upload on any failure, except where
        uploads are resumable (:func:`resumable_uploads`): then a failure of the transport
        keeps the spill and its journal for the next run to resume."""
        done = False
        try:
            upload(self._tmp, self.url, self.force, self.part_bytes, self._journal)
            done = True
        finally:
            if done or self._journal is None or not self._journal.is_file():
                self._tmp.unlink(missing_ok=True)
            self._close()

    def abort(self) -> None:
        """Give the output up before it is published (its spill and journal go too)."""
        super().abort()
        if self._journal is not None:
            self._journal.unlink(missing_ok=True)


def upload(local: Path, url: str, force: bool, part_bytes: int = PART_BYTES,
           journal: Path | None = None) -> int:
    """Copy a local file to ``url`` whole, completing the upload only at the end and
    checking what the store holds before returning (S3: :mod:`.s3_upload`; other stores:
    their fsspec backend's whole-file put, create-only by a check just before); with
    ``journal``, a multipart upload resumes from the parts it records. Returns the parts
    (or puts) sent."""
    fs, path = filesystem(url)
    if _takes_if_none_match(fs):
        from .s3_upload import S3Upload

        up = S3Upload(fs, path, local, part_bytes, create_only=not force, journal=journal)
        try:
            up.run()
        except OSError as exc:
            raise FedrcError(f"cannot write {url}: {exc}") from exc
        return up.parts_sent or 1
    if not force and fs.exists(path):
        raise FedrcError(f"{url} exists; pass --force to overwrite it")
    try:
        fs.put_file(str(local), path)
        fs.invalidate_cache(path)
        got = fs.info(path)
    except OSError as exc:
        raise FedrcError(f"cannot write {url}: {exc}") from exc
    size = local.stat().st_size
    if int(got.get("size", -1)) != size:
        raise FedrcError(f"{url}: the store holds {got.get('size')} bytes, not the {size} "
                         "bytes uploaded")
    return 1


def _takes_if_none_match(fs: Any) -> bool:
    """Stores whose writer completes an upload with ``If-None-Match: *`` (S3 and its
    compatibles, through s3fs's ``xb`` mode)."""
    protocol = fs.protocol if isinstance(fs.protocol, str) else fs.protocol[0]
    return protocol in ("s3", "s3a")


def output(loc: Location, force: bool = False, mode: int | None = None) -> AtomicFile:
    """The atomic writer of an output file or object."""
    loc = location(loc)
    if isinstance(loc, Path):
        return AtomicFile(loc, force=force, mode=mode)
    return RemoteOutput(loc, force=force, mode=mode)


def ensure_folder(loc: Location) -> None:
    """A local folder is created with its parents; an object store's prefix needs none."""
    loc = location(loc)
    if isinstance(loc, Path):
        loc.mkdir(parents=True, exist_ok=True)


def write_bytes(loc: Location, data: bytes, force: bool = False) -> None:
    """Write a whole small output atomically."""
    write_all(output(loc, force=force), data)


def create_exclusive(url: str, data: bytes) -> bool:
    """Create a small object only if there is none (one conditional put); False when one
    exists."""
    fs, path = filesystem(url)
    if _takes_if_none_match(fs):
        from .s3_upload import ObjectExists, S3Upload

        try:
            S3Upload(fs, path, data, max(PART_BYTES, len(data)), create_only=True).run()
        except ObjectExists:
            return False
        except OSError as exc:
            raise FedrcError(f"cannot write {url}: {exc}") from exc
        return True
    if fs.exists(path):
        return False
    try:
        fs.pipe_file(path, data)
    except OSError as exc:
        raise FedrcError(f"cannot write {url}: {exc}") from exc
    return True


def sweep_temps(out: Location) -> None:
    """Remove the temp files of output ``out`` that writers which died left beside it (a
    local folder; on a store an upload never completed is no object)."""
    local = local_path(location(out))
    if local is not None and local.parent.is_dir():
        from .atomic import sweep_stale_temps

        sweep_stale_temps(local)


def copy_file(src: Location, dst: Location, force: bool = False) -> None:
    """Copy a file or object to another location of any kind, streamed (memory bounded by
    the read blocks), atomic and create-only unless ``force``."""
    out = output(dst, force=force)
    try:
        with Source(src) as source:
            for piece in source.chunks():
                out.write(piece)
        out.commit()
    except BaseException:
        out.abort()
        raise


def create_only(loc: Location, data: bytes) -> bool:
    """Write a small file or object only if none is there (a no-clobber link locally, one
    conditional put on S3); False when one exists, whoever wrote it and whenever."""
    local = local_path(location(loc))
    if local is None:
        return create_exclusive(str(loc), data)
    try:
        write_bytes(local, data, force=False)
    except FedrcError:
        if info(local) is not None:
            return False
        raise
    return True


def files(folder: Location, suffix: str) -> list[Location]:
    """The files directly in a folder (objects under a prefix) whose names end with
    ``suffix``, sorted; a writer's hidden temp files are not among them. One listing."""
    local = local_path(location(folder))
    if local is None:
        return [f for f in find(str(folder), suffix)
                if "/" not in str(f)[len(str(folder).rstrip("/")) + 1:]]
    if not local.is_dir():
        return []
    return sorted(p for p in local.iterdir()
                  if p.name.endswith(suffix) and not p.name.startswith(".") and p.is_file())


def remove(loc: Location, recursive: bool = False) -> None:
    """Delete an object (or with ``recursive`` everything under a prefix); absent is fine."""
    loc = location(loc)
    if isinstance(loc, Path):
        raise TypeError("storage.remove is for objects")
    fs, path = filesystem(loc)
    try:
        fs.rm(path, recursive=recursive)
    except FileNotFoundError:
        pass


def copy(src: str, dst: str) -> None:
    """Server-side copy of one object."""
    fs, a = filesystem(src)
    _, b = filesystem(dst)
    fs.copy(a, b)
