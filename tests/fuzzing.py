"""A fuzz harness for hostile vehicle logs and checkpoints (used by tests/test_fuzz.py and by
benchmarks/fuzz.py for long campaigns).

Inputs run in one long-lived worker process (imports paid once) under an address-space limit
(RLIMIT_AS), so an input that makes the tool allocate without bound fails with MemoryError,
which the CLI reports as exit 1 — a failure of the campaign, never a machine taken down. An
input that runs past its time limit is a hang. Mutators know the two file formats well
enough to aim at what matters: record lengths, declared sizes, header numbers and nesting.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import random
import resource
import select
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
MEM_LIMIT = 4 << 30  # torch alone maps about 1 GiB of address space
MCAP_MAGIC = b"\x89MCAP0\r\n"
EXTREME_INTS = [0, 1, 2**31 - 1, 2**32 - 1, 2**40, 2**62, 2**64 - 1]
EXTREME_VALUES: list[Any] = [0, -1, 1e308, -1e308, 10**30, 10**400, 1e-320, "x", "", [], {},
                             None, True, [[[[[[[[[[[]]]]]]]]]]], "9" * 10_000]


def serve(mem_limit: int = MEM_LIMIT) -> None:
    """Worker loop: one JSON argv per stdin line, one JSON result per stdout line."""
    resource.setrlimit(resource.RLIMIT_AS, (mem_limit, mem_limit))
    from fedrc_edge.cli import main

    out = sys.stdout
    for line in sys.stdin:
        argv = json.loads(line)
        err = io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            code = main(argv)
        lines = err.getvalue().strip().splitlines()
        out.write(json.dumps({"code": code, "error": lines[-1] if lines else "",
                              "seconds": time.perf_counter() - t0,
                              "rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss})
                  + "\n")
        out.flush()


class Worker:
    """The parent's side of a worker; restarts it after a hang or a crash."""

    def __init__(self, timeout: float = 60.0, mem_limit: int = MEM_LIMIT) -> None:
        self.timeout = timeout
        self.mem_limit = mem_limit
        self.proc: subprocess.Popen[str] | None = None

    def _start(self) -> subprocess.Popen[str]:
        env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
        return subprocess.Popen(
            [sys.executable, "-c", f"from tests.fuzzing import serve; serve({self.mem_limit})"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
            text=True, env=env, cwd=ROOT)

    def run(self, argv: list[str]) -> dict[str, Any]:
        """``{"code", "error", "seconds", "rss_kb"}``; code ``"hang"`` or ``"crash"`` when the
        worker did not answer."""
        if self.proc is None or self.proc.poll() is not None:
            self.proc = self._start()
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(argv) + "\n")
        self.proc.stdin.flush()
        ready, _, _ = select.select([self.proc.stdout], [], [], self.timeout + 30)
        line = self.proc.stdout.readline() if ready else ""
        if not line:
            code = "hang" if not ready else "crash"
            self.close()
            return {"code": code, "error": "", "seconds": self.timeout, "rss_kb": 0}
        result: dict[str, Any] = json.loads(line)
        return result

    def close(self) -> None:
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            self.proc = None


# --- mutators: (original bytes, rng) -> mutated bytes ---------------------------------------

def top_level_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of an MCAP file's top-level records, as far as they parse."""
    out, pos = [], len(MCAP_MAGIC)
    while pos + 9 <= len(data):
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        out.append((pos, opcode, length))
        if pos + 9 + length > len(data):
            break
        pos += 9 + length
    return out


def flip_bytes(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(rng.choice([1, 1, 2, 4, 16])):
        b[rng.randrange(len(b))] ^= rng.randrange(1, 256)
    return bytes(b)


def truncate(data: bytes, rng: random.Random) -> bytes:
    return data[: rng.randrange(len(data))]


def log_length_field(data: bytes, rng: random.Random) -> bytes:
    recs = top_level_records(data)
    off, _, _ = rng.choice(recs)
    value = rng.choice(EXTREME_INTS + [rng.randrange(2**20)])
    b = bytearray(data)
    b[off + 1 : off + 9] = struct.pack("<Q", value)
    return bytes(b)


def log_declared_size(data: bytes, rng: random.Random) -> bytes:
    """A chunk's uncompressed_size (or its records length) set to an extreme."""
    chunks = [r for r in top_level_records(data) if r[1] == 0x06]
    if not chunks:
        return flip_bytes(data, rng)
    off, _, _ = rng.choice(chunks)
    b = bytearray(data)
    field_at = off + 9 + rng.choice([16, 16, 24])  # uncompressed_size, or the crc + more
    b[field_at : field_at + 8] = struct.pack("<Q", rng.choice(EXTREME_INTS))
    return bytes(b)


def _split_checkpoint(data: bytes) -> tuple[dict[str, Any], bytes]:
    n = int.from_bytes(data[:8], "little")
    return json.loads(data[8 : 8 + n]), data[8 + n :]


def _join_checkpoint(outer: dict[str, Any], rest: bytes) -> bytes:
    raw = json.dumps(outer, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    return len(raw).to_bytes(8, "little") + raw + rest


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


def header_value(data: bytes, rng: random.Random) -> bytes:
    """One field of the fedrc header replaced by an extreme value or a deep nest."""
    outer, rest = _split_checkpoint(data)
    inner = json.loads(outer["__metadata__"]["fedrc"])
    path = rng.choice(_paths(inner)[1:])
    node = inner
    for k in path[:-1]:
        node = node[k]
    value = rng.choice(EXTREME_VALUES)
    text = json.dumps(inner, separators=(",", ":"))
    if rng.random() < 0.1:  # a nest deeper than any parser's recursion limit
        node[path[-1]] = "__DEEP__"
        text = json.dumps(inner, separators=(",", ":")).replace('"__DEEP__"',
                                                               "[" * 3000 + "]" * 3000)
    else:
        node[path[-1]] = value
        text = json.dumps(inner, separators=(",", ":"))
    outer["__metadata__"]["fedrc"] = text
    return _join_checkpoint(outer, rest)


def tensor_entry(data: bytes, rng: random.Random) -> bytes:
    """A tensor's dtype, shape or offsets in the safetensors header changed."""
    outer, rest = _split_checkpoint(data)
    name = rng.choice([k for k in outer if k != "__metadata__"])
    entry = outer[name]
    key = rng.choice(["dtype", "shape", "data_offsets"])
    if key == "dtype":
        entry[key] = rng.choice(["F64", "F16", "I64", "U8", "BOOL", "X9"])
    elif key == "shape":
        entry[key] = rng.choice([[], [0], [2**40], [-1], [1] * 9, [3, 3]])
    else:
        entry[key] = [rng.choice(EXTREME_INTS), rng.choice(EXTREME_INTS)]
    return _join_checkpoint(outer, rest)


def header_length(data: bytes, rng: random.Random) -> bytes:
    return struct.pack("<Q", rng.choice(EXTREME_INTS)) + data[8:]


LOG_MUTATORS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "flip": flip_bytes, "truncate": truncate, "length": log_length_field,
    "declared-size": log_declared_size,
}
CHECKPOINT_MUTATORS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "flip": flip_bytes, "truncate": truncate, "header-value": header_value,
    "tensor-entry": tensor_entry, "header-length": header_length,
}


# --- schema and message-definition text: a log whose messages are valid but whose schema is
# mutated, written with the official mcap writer --------------------------------------------

DEFINITION_TOKENS = ["uint8", "uint32", "string", "int64", "float64", "bool", "[]", "[3]",
                     "[<=2]", "<=", "=", "#", "/", "MSG:", "std_msgs/Header", "Time", "::",
                     "x" * 300, "\x00", "\u00e9", "=" * 80, "8", "-1", "foo/msg/Bar", " "]


def mutate_text(text: str, rng: random.Random) -> str:
    """Line-level edits of a ROS 2 message definition: drop, repeat, swap or rewrite lines,
    splice in tokens the parser gives meaning to."""
    lines = text.split("\n")
    for _ in range(rng.randint(1, 4)):
        i = rng.randrange(len(lines))
        op = rng.choice(["drop", "repeat", "swap", "token", "words"])
        if op == "drop" and len(lines) > 1:
            del lines[i]
        elif op == "repeat":
            lines.insert(i, lines[i])
        elif op == "swap":
            j = rng.randrange(len(lines))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "token":
            words = lines[i].split(" ")
            words[rng.randrange(len(words))] = rng.choice(DEFINITION_TOKENS)
            lines[i] = " ".join(words)
        else:
            lines[i] = " ".join(rng.choice(DEFINITION_TOKENS)
                                for _ in range(rng.randint(1, 4)))
    return "\n".join(lines)


def _ros2_messages() -> tuple[bytes, bytes]:
    """A valid CDR CompressedImage (a PNG image) and its mask, by mcap-ros2's encoder."""
    import cv2
    import numpy as np
    from mcap_ros2._dynamic import serialize_dynamic

    from fedrc_edge.vehicle_logs.writer import COMPRESSED_MSGDEF

    enc = serialize_dynamic("sensor_msgs/msg/CompressedImage", COMPRESSED_MSGDEF)
    encode = enc["sensor_msgs/msg/CompressedImage"]
    hdr = {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "cam"}
    png = cv2.imencode(".png", np.full((8, 8, 3), 7, np.uint8))[1].tobytes()
    mask = cv2.imencode(".png", np.ones((8, 8), np.uint8))[1].tobytes()
    return (encode({"header": hdr, "format": "png", "data": png}),
            encode({"header": hdr, "format": "png", "data": mask}))


def schema_log(path: Path, name: str, encoding: str, schema: bytes, message_encoding: str,
               image: bytes, mask: bytes) -> Path:
    """One labelled frame on a schema given as bytes (the official writer stores it as is)."""
    from mcap.writer import Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(name, encoding, schema)
        for topic, data in (("/camera/image", image), ("/camera/labels", mask)):
            ch = w.register_channel(topic, message_encoding, sid)
            w.add_message(ch, log_time=1, data=data, publish_time=1)
        w.finish()
    return path


def run_schema_text(worker: Worker, corpus: Corpus, campaign: Campaign,
                    rng: random.Random) -> None:
    """A log whose ROS 2 message definition (or protobuf descriptor) is mutated: `inspect`
    and `stats` must treat it as damage (exit 0 or 3), never fail."""
    from fedrc_edge.vehicle_logs.writer import COMPRESSED_MSGDEF

    target = corpus.work / "schema-logs" / "veh-s" / "drive.mcap"
    if rng.random() < 0.75:
        image, mask = _ros2_messages()
        schema_log(target, "sensor_msgs/msg/CompressedImage", "ros2msg",
                   mutate_text(COMPRESSED_MSGDEF, rng).encode(), "cdr", image, mask)
        what = "schema/ros2msg"
    else:
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from mcap_protobuf.schema import build_file_descriptor_set

        fds = bytearray(build_file_descriptor_set(CompressedImage).SerializeToString())
        for _ in range(rng.randint(1, 8)):
            fds[rng.randrange(len(fds))] = rng.randrange(256)
        msg = CompressedImage(format="png", data=b"\x89PNG").SerializeToString()
        schema_log(target, "foxglove.CompressedImage", "protobuf", bytes(fds), "protobuf",
                   msg, msg)
        what = "schema/protobuf"
    for argv in (["inspect", str(target)],
                 ["stats", str(target.parent.parent), "--no-cache", "--label-space",
                  "camvid11"]):
        campaign.add(argv, worker.run(argv), what)


@dataclass
class Campaign:
    """Counts over a campaign: inputs, exit codes, the worst memory and time."""

    inputs: int = 0
    codes: dict[str, int] = field(default_factory=dict)
    peak_rss_kb: int = 0
    slowest: float = 0.0
    failures: list[dict[str, Any]] = field(default_factory=list)

    def add(self, argv: list[str], result: dict[str, Any], what: str) -> None:
        self.inputs += 1
        code = str(result["code"])
        self.codes[code] = self.codes.get(code, 0) + 1
        self.peak_rss_kb = max(self.peak_rss_kb, int(result["rss_kb"]))
        self.slowest = max(self.slowest, float(result["seconds"]))
        if code not in ("0", "3"):
            self.failures.append({"what": what, "argv": argv, **result})


@dataclass
class Corpus:
    """Valid inputs to mutate, and where mutated copies go."""

    logs: list[Path]
    checkpoint: Path
    partner: Path  # a valid edge checkpoint to merge a mutated one with
    test_logs: Path  # labelled logs for `evaluate`
    work: Path
    base: Path  # a valid global checkpoint, mutated as the base of `ingest`
    train_logs: Path  # one city's logs for `ingest`
    compressed: tuple[Path, ...] = ()  # two top-k edges of one round (issue 46)


def run_one(worker: Worker, corpus: Corpus, campaign: Campaign, rng: random.Random) -> None:
    """Mutate one input, run the commands that read it, record what they returned."""
    if rng.random() < 0.7:
        src = rng.choice(corpus.logs)
        name = rng.choice(sorted(LOG_MUTATORS))
        data = LOG_MUTATORS[name](src.read_bytes(), rng)
        folder = corpus.work / "logs" / "veh-x"
        folder.mkdir(parents=True, exist_ok=True)
        target = folder / "drive.mcap"
        target.write_bytes(data)
        for argv in (["inspect", str(target)],
                     ["stats", str(folder.parent), "--no-cache", "--label-space", "camvid11"]):
            campaign.add(argv, worker.run(argv), f"log/{name}")
        return
    name = rng.choice(sorted(CHECKPOINT_MUTATORS))
    out = corpus.work / "merged.fedrc"
    out.unlink(missing_ok=True)
    target = corpus.work / "mutant.fedrc"
    if rng.random() < 0.1:  # a hostile base reaching an edge
        target.write_bytes(CHECKPOINT_MUTATORS[name](corpus.base.read_bytes(), rng))
        runs = [["ingest", str(corpus.train_logs), "--base", str(target), "--edge-id", "e",
                 "--local-steps", "1", "--out", str(out), "--stats-cache",
                 str(corpus.work / "cache")]]
        for argv in runs:
            campaign.add(argv, worker.run(argv), f"base/{name}")
        return
    if corpus.compressed and rng.random() < 0.25:  # a compressed contribution (issue 46)
        src, partner = corpus.compressed[:2] if rng.random() < 0.5 \
            else corpus.compressed[1::-1]
        target.write_bytes(CHECKPOINT_MUTATORS[name](src.read_bytes(), rng))
        for argv in (["inspect", str(target)],
                     ["merge", str(target), str(partner), "--base", str(corpus.base),
                      "--out", str(out), "--allow-shared-logs"]):
            campaign.add(argv, worker.run(argv), f"compressed/{name}")
        return
    target.write_bytes(CHECKPOINT_MUTATORS[name](corpus.checkpoint.read_bytes(), rng))
    runs = [["inspect", str(target)], ["merge", str(target), str(corpus.partner), "--out",
                                       str(out)]]
    if rng.random() < 0.15:
        runs.append(["evaluate", str(target), str(corpus.test_logs), "--device", "cpu"])
    for argv in runs:
        campaign.add(argv, worker.run(argv), f"checkpoint/{name}")


def build_corpus(work: Path) -> Corpus:
    """Example logs in three compressions and a real edge checkpoint of the tiny model."""
    from fedrc_edge.cli import main
    from fedrc_edge.experiments.demo import example_logs
    from fedrc_edge.vehicle_logs.reader import VehicleLog
    from fedrc_edge.vehicle_logs.writer import LabelledFrame, write_vehicle_log

    logs_root = example_logs()
    src = sorted(logs_root.glob("city-a/*/*.mcap"))
    work.mkdir(parents=True, exist_ok=True)
    frames = [LabelledFrame(f.stamp, f.image, f.mask) for f in VehicleLog(src[0]).frames()][:4]
    logs = list(src)
    for comp, enc in (("lz4", "rgb8"), ("none", "png")):
        p = work / f"corpus-{comp}.mcap"
        if not p.exists():
            write_vehicle_log(p, frames, "veh-c", "camvid11", image_encoding=enc,
                              chunk_size=4000, compression=comp)
        logs.append(p)
    g0, a, b = work / "g0.fedrc", work / "a.fedrc", work / "b.fedrc"
    quiet = contextlib.redirect_stdout(io.StringIO())
    if not b.exists():
        with quiet, contextlib.redirect_stderr(io.StringIO()):
            for args in (["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                          "--input-size", "32x48", "--out", str(g0)],
                         ["ingest", str(logs_root / "city-a"), "--base", str(g0), "--edge-id",
                          "city-a", "--local-steps", "1", "--out", str(a)],
                         ["ingest", str(logs_root / "city-b"), "--base", str(g0), "--edge-id",
                          "city-b", "--local-steps", "1", "--out", str(b)]):
                assert main(args) == 0, args
    compressed = (work / "ctopk-a.fedrc", work / "ctopk-b.fedrc")
    for out, codec, city in ((compressed[0], "topk:k=0.05", "city-a"),
                             (compressed[1], "topk:k=0.05", "city-b")):
        if not out.exists():
            with quiet, contextlib.redirect_stderr(io.StringIO()):
                assert main(["ingest", str(logs_root / city), "--base", str(g0), "--edge-id",
                             city, "--local-steps", "1", "--compress", codec, "--state-dir",
                             str(work / f"state-{city}"), "--out", str(out)]) == 0
    return Corpus(logs, a, b, logs_root / "test", work, g0, logs_root / "city-a", compressed)
