"""What a file is, from its first bytes: the formats users hand a command by mistake, so
that a refusal names what the file is rather than the format it is not."""

from __future__ import annotations

LFS_POINTER = b"version https://git-lfs.github.com/spec/v1"

# what a file given by mistake usually is, by its first bytes
KNOWN_MAGIC = (
    (LFS_POINTER, "a Git LFS pointer (the file itself was never fetched: run `git lfs "
                  "pull` where it was cloned)"),
    (b"\x89PNG\r\n\x1a\n", "a PNG image"), (b"\xff\xd8\xff", "a JPEG image"),
    (b"PK\x03\x04", "a zip archive (a TorchScript model or a torch.save file?)"),
    (b"\x1f\x8b", "a gzip file"), (b"%PDF", "a PDF document"),
    (b"\x80\x02", "a Python pickle (never loaded here)"),
    (b"\x80\x04", "a Python pickle (never loaded here)"),
)
SNIFF_BYTES = len(LFS_POINTER)  # enough bytes to tell every kind above apart


def known_kind(head: bytes) -> str | None:
    """The kind of file ``head`` (its first bytes) starts, among the usual mistakes."""
    return next((what for sig, what in KNOWN_MAGIC if head.startswith(sig)), None)
