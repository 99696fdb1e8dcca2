"""Defaults and words that fit: input size by label space, names typed wrong are wrong use
(exit 2), URLs as typed, messages that name the user's choice and the fix, no temp-file
names, and files written with the user's umask."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from fedrc_edge.cli import main
from fedrc_edge.files import atomic
from fedrc_edge.formats.checkpoint import read_header


def _err(capsys: pytest.CaptureFixture[str]) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


def test_the_input_size_follows_the_label_space(tmp_path: Path) -> None:
    for space, size in (("camvid11", [360, 480]), ("cityscapes-labelid", [512, 1024]),
                        ("carla", [512, 1024])):
        out = tmp_path / f"{space}.fedrc"
        assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", space,
                     "--out", str(out)]) == 0
        assert read_header(out).to_json()["model"]["input_size"] == size


def test_names_typed_wrong_are_wrong_use(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                         ) -> None:
    capsys.readouterr()
    for args, word in ((["init", "--model", "unet"], "unknown model 'unet'"),
                       (["init", "--label-space", "kitti"], "unknown label space 'kitti'"),
                       (["init", "--strategy", "fedsgd"], "unknown strategy 'fedsgd'"),
                       (["import", "kitti", str(tmp_path)], "unknown dataset 'kitti'")):
        assert main([*args, "--out", str(tmp_path / "x")]) == 2, args
        assert word in _err(capsys)
    assert main(["keys", "show", "s3://fleet/cloud.pub"]) == 2
    assert "s3://fleet/cloud.pub: give a local path (URLs are taken for logs and " \
        "checkpoints only)" in capsys.readouterr().err


def test_unreachable_object_store_is_one_line(monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    s3fs = pytest.importorskip("s3fs", reason="s3fs is in the test extras")
    monkeypatch.setattr(s3fs.S3FileSystem, "retries", 1)  # s3fs retries 5 times, ~12 s
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "x")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "y")
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:1")
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")
    assert main(["stats", "s3://fleet/munich/"]) == 3
    err = _err(capsys)
    assert err.startswith("error: object store: EndpointConnectionError: Could not connect")
    assert "\n" not in err.strip()


def test_label_space_mistake_names_the_choice_and_the_fix(
        tmp_path: Path, example_logs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space",
                 "cityscapes-labelid", "--input-size", "32x32", "--out", str(g0)]) == 0
    capsys.readouterr()
    assert main(["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "a",
                 "--out", str(tmp_path / "e.fedrc")]) == 3
    err = _err(capsys)
    assert "`fedrc init --label-space cityscapes-labelid`" in err
    assert "made with `fedrc init --label-space camvid11`" in err


def test_files_follow_the_umask_and_errors_name_the_output(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
        ) -> None:
    init = ["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
            "--input-size", "32x32", "--out"]
    for mask, mode in ((0o022, 0o644), (0o077, 0o600)):
        old = os.umask(mask)
        try:
            out = tmp_path / f"g-{mask:o}.fedrc"
            assert main([*init, str(out)]) == 0
        finally:
            os.umask(old)
        assert stat.S_IMODE(out.stat().st_mode) == mode
    assert main(["keys", "new", "--out", str(tmp_path / "k")]) == 0
    assert stat.S_IMODE((tmp_path / "k.key").stat().st_mode) == 0o600

    def full(fd: int, data: object) -> int:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "write", full)
    capsys.readouterr()
    assert main([*init, str(tmp_path / "full.fedrc")]) == 3
    err = _err(capsys)
    assert err == f"error: cannot write {tmp_path / 'full.fedrc'}: No space left on device"
    assert list(tmp_path.glob(".full.fedrc.*")) == []


def test_messages_say_what_to_do(tmp_path: Path, example_logs: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    """A wrong base names the round and sha256 the edges started from; one edge is merged
    with a word that it was not screened; an empty log folder shows the layout; a PNG
    given to inspect is named; a misspelt model or strategy gets a suggestion."""
    import hashlib

    g0, g1, e = tmp_path / "g0.fedrc", tmp_path / "g1.fedrc", tmp_path / "e.fedrc"
    for g, seed in ((g0, "0"), (g1, "1")):
        assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                     "--input-size", "32x32", "--seed", seed, "--out", str(g)]) == 0
    assert main(["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "a",
                 "--local-steps", "1", "--out", str(e)]) == 0
    capsys.readouterr()
    assert main(["merge", str(e), "--base", str(g1), "--out", str(tmp_path / "x.fedrc")]) == 3
    sha0 = hashlib.sha256(g0.read_bytes()).hexdigest()
    assert f"they started from round 0, sha256 {sha0}" in _err(capsys)
    assert main(["merge", str(e), "--base", str(g0), "--out", str(tmp_path / "g.fedrc")]) == 0
    assert "one edge: its update is not screened" in capsys.readouterr().err
    (tmp_path / "junk").mkdir()
    assert main(["stats", str(tmp_path / "junk")]) == 3
    assert "one subfolder per vehicle: LOGDIR/VEHICLE/DRIVE.mcap" in _err(capsys)
    png = tmp_path / "image.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    assert main(["inspect", str(png)]) == 3
    assert "is a PNG image: not an MCAP file, nor a .fedrc checkpoint" in _err(capsys)
    assert main(["init", "--model", "deeplabv3plus-tiyn", "--label-space", "camvid11",
                 "--out", str(tmp_path / "y.fedrc")]) == 2
    assert "unknown model 'deeplabv3plus-tiyn' (did you mean 'deeplabv3plus-tiny'?)" \
        in _err(capsys)
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--strategy", "fedavgn", "--out", str(tmp_path / "y.fedrc")]) == 2
    assert "(did you mean 'fedavg" in _err(capsys)


def test_evaluate_names_a_scoring_fix_not_a_training_one(tmp_path: Path, example_logs: Path,
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    g = tmp_path / "g.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "cityscapes-labelid",
                 "--input-size", "32x32", "--out", str(g)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(g), str(example_logs / "test")]) == 3
    err = _err(capsys)
    assert "score a model that predicts 'camvid11'" in err and "start from" not in err


def test_stats_and_inspect_say_what_var_is(example_logs: Path, g0: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """The cloud's var below both edges' is the paper's delta^2 (a variance of means)."""
    capsys.readouterr()
    assert main(["stats", str(example_logs / "city-a"), "--no-cache"]) == 0
    assert "var is the paper's delta^2" in capsys.readouterr().out
    e = tmp_path / "e.fedrc"
    assert main(["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "a",
                 "--local-steps", "1", "--out", str(e)]) == 0
    capsys.readouterr()
    assert main(["inspect", str(e)]) == 0
    assert "var: the paper's delta^2" in capsys.readouterr().out


def test_a_wrong_label_space_override_is_said_and_refused(
        tmp_path: Path, example_logs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """CamVid logs read as Cityscapes labelIds on a Cityscapes base: 3,388 of 138,240 mask
    pixels survive (2.5%, counted by hand from the logs' masks below). Refused, naming the
    fix; with --allow-label-loss it trains and warns for each vehicle."""
    import numpy as np

    from fedrc_edge.maths.labels import label_space
    from fedrc_edge.vehicle_logs.reader import VehicleLog

    lut = label_space("cityscapes-labelid").lut
    kept = total = 0
    for log in sorted((example_logs / "city-a").rglob("*.mcap")):
        for f in VehicleLog(log).frames():
            kept += int(np.sum(lut[f.mask] != 255))
            total += f.mask.size
    g = tmp_path / "c0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space",
                 "cityscapes-labelid", "--input-size", "32x32", "--out", str(g)]) == 0
    ingest = ["ingest", str(example_logs / "city-a"), "--base", str(g), "--edge-id", "a",
              "--label-space", "cityscapes-labelid", "--local-steps", "1"]
    capsys.readouterr()
    assert main([*ingest, "--out", str(tmp_path / "e.fedrc")]) == 3
    err = _err(capsys)
    assert (kept, total) == (3388, 138240)
    assert "(2.5%) map to a class in label space 'cityscapes-labelid'" in err
    assert "--allow-label-loss" in err and not (tmp_path / "e.fedrc").exists()
    assert main([*ingest, "--allow-label-loss", "--out", str(tmp_path / "e.fedrc")]) == 0
    warned = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")]
    assert len(warned) == 2 and all("check --label-space" in w for w in warned)


LFS = (b"version https://git-lfs.github.com/spec/v1\n"
       b"oid sha256:4d7a214614ab2935c943f9e0ff69d22eadbb8f32b1258daaa5e2ca24d17e2393\n"
       b"size 12345\n")  # a pointer as `git lfs` writes it (its spec, v1)


def test_a_git_lfs_pointer_is_named_as_one(tmp_path: Path, g0: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 49: a log left as a Git LFS pointer was `not a safetensors file (header
    length ... is invalid)` in inspect and `not an MCAP file` elsewhere."""
    log = tmp_path / "fleet" / "veh-1" / "drive.mcap"
    log.parent.mkdir(parents=True)
    log.write_bytes(LFS)
    for argv in (["inspect", str(log)], ["stats", str(tmp_path / "fleet"), "--no-cache"],
                 ["ingest", str(tmp_path / "fleet"), "--base", str(g0), "--edge-id", "e",
                  "--out", str(tmp_path / "e.fedrc")]):
        capsys.readouterr()
        assert main(argv) == 3, argv
        err = _err(capsys)
        assert "a Git LFS pointer" in err and "git lfs pull" in err, (argv, err)


def test_inspect_decides_by_content_and_says_what_it_tried(
        tmp_path: Path, g0: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A checkpoint named .mcap is inspected as the checkpoint it is; a file that is
    neither names both formats, whatever its name."""
    named = tmp_path / "really-a-checkpoint.mcap"
    named.write_bytes(g0.read_bytes())
    assert main(["inspect", str(named), "--json"]) == 0
    assert '"kind": "global"' in capsys.readouterr().out
    text = tmp_path / "notes.mcap"
    text.write_bytes(b"just some notes, not a log\n")
    assert main(["inspect", str(text)]) == 3
    err = _err(capsys)
    assert "not an MCAP file (no MCAP magic), nor a .fedrc checkpoint" in err, err
    broken = tmp_path / "cut.mcap"  # a checkpoint cut short, named as a log
    broken.write_bytes(g0.read_bytes()[:200])
    assert main(["inspect", str(broken)]) == 3
    err = _err(capsys)
    assert "MCAP" not in err and "header" in err, err  # judged as the checkpoint it is


def test_key_mistakes_name_the_path_and_what_was_expected(
        tmp_path: Path, g0: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 47, item 4: a key path that is a folder gave `error: Is a directory: 3`, a
    public key given to --sign-key `private key is readable by others`."""
    assert main(["keys", "new", "--out", str(tmp_path / "A")]) == 0
    assert main(["keys", "new", "--out", str(tmp_path / "cloud")]) == 0
    (tmp_path / "B.pub").mkdir()
    (tmp_path / "junk.pub").write_text("hello\n")
    init = ["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
            "--input-size", "32x32", "--out", str(tmp_path / "g.fedrc"), "--sign-key"]
    cases = [
        (init + [str(tmp_path / "A.pub")], "A.pub: is a public key, where a private key is "
                                           "expected"),
        (init + [str(tmp_path / "B.pub")], "B.pub: is a folder, where a private key file is "
                                           "expected"),
    ]
    for entry, why in (("B.pub", "is a folder, where a key file is expected"),
                       ("junk.pub", "not a key file (no PEM block)"),
                       ("A.key", "is a private key, where a public key is expected")):
        roster = tmp_path / f"roster-{entry}.toml"
        roster.write_text(f'cloud = "cloud.pub"\nX = "{entry}"\n')
        cases.append((["merge", str(g0), "--trusted-keys", str(roster), "--out",
                       str(tmp_path / "x.fedrc")], f"entry 'X': {tmp_path / entry}: {why}"))
    for argv, expected in cases:
        capsys.readouterr()
        assert main(argv) == 3, argv
        err = _err(capsys)
        assert expected in err, (argv, err)
        assert "Errno" not in err and ": 3" not in err
