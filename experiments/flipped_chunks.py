"""One byte flipped in each chunk of a vehicle log in turn (issue 48): the pairs each
damaged copy keeps and the damage the reader counts, as a Markdown table.

    python experiments/flipped_chunks.py out/camvid-logs/camvid-0016E5/0016E5-v1/*.mcap

Chunks are found by walking the top-level records as the MCAP spec frames them; the byte
flipped is the middle one of each chunk's records area."""

from __future__ import annotations

import struct
import sys
import tempfile
from pathlib import Path

from fedrc_edge.vehicle_logs.reader import VehicleLog


def chunk_spans(data: bytes) -> list[tuple[int, int]]:
    spans, pos = [], 8
    while pos + 9 <= len(data):
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if opcode == 0x06:
            (clen,) = struct.unpack_from("<I", data, pos + 9 + 28)
            spans.append((pos + 9 + 32 + clen + 8, pos + 9 + length))
        if opcode == 0x02:
            break
        pos += 9 + length
    return spans


def main(path: str) -> None:
    data = Path(path).read_bytes()
    whole = VehicleLog(path)
    for _ in whole.frames():
        pass
    print(f"{path}: {whole.report.pairs} pairs in {whole.report.chunks} chunks\n")
    print("| chunk flipped | pairs kept | chunks lost | messages without a channel "
          "| damage entries |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for k, (start, end) in enumerate(chunk_spans(data)):
            bad = bytearray(data)
            bad[(start + end) // 2] ^= 0xFF
            p = Path(tmp) / f"bad-{k}.mcap"
            p.write_bytes(bytes(bad))
            log = VehicleLog(p)
            for _ in log.frames():
                pass
            r = log.report
            print(f"| {k} | {r.pairs} of {whole.report.pairs} | {r.chunks_lost} | "
                  f"{r.unknown_channel} | {len(r.damage)} |")


if __name__ == "__main__":
    main(sys.argv[1])
