"""Full disks and read-only folders at every write of a federation (issue 44, item 7): the
federation folder at an edge's contribution and at the cloud's global, an edge's state
folder, and the spill file of an ``s3://`` output. Each gives one ``error:`` line and
exit 3, leaves nothing half-published (no output, no temp file, no open upload), and the
same step succeeds once space returns.

The disks are tmpfs filesystems the test mounts (and resizes with ``mount -o remount``),
so the kernel itself answers ENOSPC and EROFS; where mounting is not allowed (not root,
no CAP_SYS_ADMIN), the tests skip saying so."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ["--local-steps", "1", "--device", "cpu"]


class SmallDisk:
    """A tmpfs mounted at ``path``; ``resize(bytes)`` and ``read_only()`` change it."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def resize(self, size: int) -> None:
        subprocess.run(["mount", "-o", f"remount,rw,size={size}", str(self.path)], check=True)

    def read_only(self) -> None:
        subprocess.run(["mount", "-o", "remount,ro", str(self.path)], check=True)

    def used(self) -> int:
        st = os.statvfs(self.path)
        return (st.f_blocks - st.f_bfree) * st.f_frsize


@pytest.fixture
def disk(tmp_path: Path) -> Iterator[Callable[[str, int], SmallDisk]]:
    mounted: list[Path] = []

    def make(name: str, size: int) -> SmallDisk:
        path = tmp_path / name
        path.mkdir()
        res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs",
                              str(path)], capture_output=True, text=True)
        if res.returncode != 0:
            pytest.skip(f"cannot mount a small filesystem here ({res.stderr.strip()}); "
                        "the kernel's ENOSPC needs one")
        mounted.append(path)
        return SmallDisk(path)

    yield make
    for path in mounted:
        subprocess.run(["umount", str(path)], check=False)


def _fedrc(args: list[str], env: dict[str, str] | None = None) -> tuple[int, str]:
    p = subprocess.run([sys.executable, "-m", "fedrc_edge.cli", *args], cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})},
                       capture_output=True, text=True, timeout=600)
    return p.returncode, p.stderr


def _one_error(stderr: str, *words: str) -> str:
    errors = [ln for ln in stderr.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1, stderr
    for w in words:
        assert w in errors[0], errors[0]
    assert "Traceback" not in stderr
    return errors[0]


def _hidden(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.name.startswith(".")]


def _init(out: Path, strategy: str) -> Path:
    assert _fedrc(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                   "--input-size", "32x32", "--strategy", strategy, "--out", str(out)])[0] == 0
    return out


@pytest.fixture
def g0(tmp_path: Path) -> Path:
    return _init(tmp_path / "g0.fedrc", "fedrc")


def test_a_full_federation_folder_at_the_edge_and_at_the_cloud(
        disk: Callable[[str, int], SmallDisk], g0: Path, example_logs: Path) -> None:
    """The folder holds round 0's global and little more: the edge's contribution does
    not fit (exit 3, nothing published), then does once the disk grows; the cloud's
    global does not fit (exit 3, no global, no record, CURRENT still at round 0), then
    the same step closes the round."""
    small = disk("fed", g0.stat().st_size + (1 << 20))
    fed = small.path / "f"
    assert _fedrc(["cloud", "start", str(fed), "--base", str(g0), "--quorum", "1"])[0] == 0
    edge = ["edge", "run", str(fed), str(example_logs / "city-a"), "--edge-id", "A",
            "--local-steps", "1", "--once"]
    code, err = _fedrc(edge)
    assert code == 3
    _one_error(err, "No space left on device", "contribution")
    assert not list((fed / "rounds").glob("000001/edges/*/*.fedrc"))
    assert not _hidden(fed)
    small.resize(small.used() + 2 * g0.stat().st_size + (2 << 20))
    assert _fedrc(edge)[0] == 0
    small.resize(small.used() + (256 << 10))  # the global (4 MiB) cannot fit now
    code, err = _fedrc(["cloud", "run", str(fed), "--once"])
    assert code == 3
    _one_error(err, "No space left on device", "global")
    assert not list((fed / "rounds" / "000001").glob("global*"))
    assert not list((fed / "rounds" / "000001").glob("record*"))
    assert '"round": 0' in (fed / "CURRENT").read_text()
    assert not _hidden(fed)
    small.resize(small.used() + 2 * g0.stat().st_size + (2 << 20))
    assert _fedrc(["cloud", "run", str(fed), "--once"])[0] == 0
    assert '"round": 1' in (fed / "CURRENT").read_text()
    assert len(list((fed / "rounds" / "000001").glob("record*"))) == 1
    small.read_only()
    code, err = _fedrc(edge)  # round 2: nowhere to write
    assert code == 3
    _one_error(err, "Read-only file system")


def test_a_full_state_folder_commits_nothing_and_the_same_ingest_then_succeeds(
        disk: Callable[[str, int], SmallDisk], g0: Path, example_logs: Path,
        tmp_path: Path) -> None:
    """SCAFFOLD keeps its control variates in the state folder (a model's worth): on a
    disk too small for them, ingest exits 3 and neither the checkpoint nor any state is
    committed; with room, the same command succeeds."""
    g0 = _init(tmp_path / "g0-scaffold.fedrc", "scaffold")
    small = disk("state", 512 << 10)
    out = tmp_path / "e.fedrc"
    args = ["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "A",
            *TRAIN, "--out", str(out), "--state-dir", str(small.path / "s")]
    code, err = _fedrc(args)
    assert code == 3
    _one_error(err, "No space left on device")
    assert not out.exists()
    assert not _hidden(small.path) and not list(small.path.rglob("CURRENT*"))
    small.resize(64 << 20)
    code, err = _fedrc(args)
    assert code == 0, err
    assert out.is_file() and list(small.path.rglob("CURRENT*"))


def test_a_full_spill_disk_leaves_no_object_and_no_open_upload(
        disk: Callable[[str, int], SmallDisk], g0: Path, tmp_path: Path) -> None:
    """An s3:// output is spilled to TMPDIR first: a TMPDIR too small gives one error
    line, no object and no open multipart upload in the bucket, no spill file left; with
    room the same copy succeeds."""
    pytest.importorskip("s3fs", reason="s3fs is in the test extras")
    pytest.importorskip("moto", reason="moto[server] is in the test extras")
    from .s3_server import CREDENTIALS, s3_server

    small = disk("spill", 1 << 20)
    with s3_server() as srv:
        c = srv.client()
        c.create_bucket(Bucket="spill")
        env = {**CREDENTIALS, "AWS_ENDPOINT_URL": srv.endpoint, "TMPDIR": str(small.path)}
        args = ["merge", str(tmp_path / "e.fedrc"), "--base", str(g0), "--out",
                "s3://spill/g1.fedrc"]
        edge = ["ingest", str(Path(__file__).parents[1] / "fedrc_edge" / "data" /
                              "example_logs" / "city-a"), "--base", str(g0), "--edge-id",
                "A", *TRAIN, "--out", str(tmp_path / "e.fedrc")]
        assert _fedrc(edge)[0] == 0
        code, err = _fedrc(args, env)
        assert code == 3
        _one_error(err, "No space left on device")
        assert "Contents" not in c.list_objects_v2(Bucket="spill")
        assert not c.list_multipart_uploads(Bucket="spill").get("Uploads")
        assert not list(small.path.iterdir())
        small.resize(64 << 20)
        code, err = _fedrc(args, env)
        assert code == 0, err
        assert [o["Key"] for o in c.list_objects_v2(Bucket="spill")["Contents"]] == [
            "g1.fedrc"]
