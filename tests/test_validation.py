"""Numbers and files validated before any work (issue 23): every option and config value is
checked for type, finiteness and range (exit 2, one line naming it), every file read for
configuration is bounded and refused when it is not a regular file, unsupported schemes are
refused as typed, and what a checkpoint or a log says is checked before training. Each
case is the attack itself; nothing beside the named outputs changes."""

from __future__ import annotations

import contextlib
import io
import json
import os
import threading
from pathlib import Path

import pytest
import safetensors.torch

from fedrc_edge.cli import main, one_line
from fedrc_edge.files import backends

from .helpers import header, model_tensors


def _run(argv: list[str]) -> tuple[int, list[str]]:
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, [ln for ln in err.getvalue().strip().splitlines()
                  if not ln.startswith("fedrc ")]


def _refused(argv: list[str], code: int, *words: str) -> None:
    got, lines = _run(argv)
    assert got == code and len(lines) == 1 and lines[0].startswith("error: "), (argv, lines)
    for w in words:
        assert w in lines[0], (w, lines[0])


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}



@pytest.fixture
def edges(tmp_path: Path, g0: Path, example_logs: Path) -> list[Path]:
    out = []
    for city in ("city-a", "city-b"):
        out.append(tmp_path / f"{city}.fedrc")
        assert main(["ingest", str(example_logs / city), "--base", str(g0), "--edge-id", city,
                     "--local-steps", "1", "--out", str(out[-1])]) == 0
    return out


@pytest.mark.parametrize("option, value, words", [
    ("--lr", "inf", "--lr must be a finite number in (0, inf), got inf"),
    ("--lr", "1e309", "--lr must be a finite number"),
    ("--lr", "-1", "--lr must be a finite number in (0, inf)"),
    ("--weight-decay", "nan", "--weight-decay must be a finite number in [0, inf), got nan"),
    ("--cache-frames", "-5", "--cache-frames must be an integer in [0, "),
    ("--seed", "99999999999999999999", "--seed must be an integer in [0, 9223372036854775807]"),
])
def test_ingest_options_are_checked_before_any_work(tmp_path: Path, g0: Path,
                                                    example_logs: Path, option: str,
                                                    value: str, words: str) -> None:
    before = _files(tmp_path)
    _refused(["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "a",
              "--stats-cache", str(tmp_path / "cache"), "--out", str(tmp_path / "e.fedrc"),
              option, value], 2, words)
    assert _files(tmp_path) == before  # no statistics pass ran (the cache stayed empty)


@pytest.mark.parametrize("option, value, words", [
    ("--max-update-ratio", "inf", "--max-update-ratio must be a finite number in (0, inf)"),
    ("--max-update-ratio", "nan", "got nan"),
    ("--max-weight", "nan", "--max-weight must be a finite number in (0, 1]"),
    ("--max-weight", "1.5", "got 1.5"),
])
def test_merge_options_are_checked(tmp_path: Path, edges: list[Path], option: str, value: str,
                                   words: str) -> None:
    _refused(["merge", *map(str, edges), "--out", str(tmp_path / "g.fedrc"), option, value],
             2, words)
    config = tmp_path / "merge.toml"
    config.write_text(f"{option[2:].replace('-', '_')} = {value}\n")
    _refused(["merge", *map(str, edges), "--out", str(tmp_path / "g.fedrc"), "--config",
              str(config)], 2, words)
    assert not (tmp_path / "g.fedrc").exists()


@pytest.mark.parametrize("rule, option, value, words", [
    ("trimmed-mean", "--trim-beta", "nan", "--trim-beta must be a finite number in [0, 0.5]"),
    ("trimmed-mean", "--trim-beta", "0.5", "--trim-beta must be below 0.5"),
    ("clip", "--clip-factor", "inf", "--clip-factor must be a finite number in (0, inf)"),
    ("clip", "--clip-factor", "0", "--clip-factor must be a finite number in (0, inf)"),
    ("multi-krum", "--krum-f", "-1", "--krum-f must be an integer in [0, "),
    ("median", "--krum-f", "1", "robust rule median takes no --krum-f"),
    ("bulyan", "--krum-f", "1", "unknown robust rule 'bulyan'"),
])
def test_robust_rule_parameters_are_checked(tmp_path: Path, edges: list[Path], rule: str,
                                            option: str, value: str, words: str) -> None:
    """On the command line and in a --config file alike (exit 2, nothing written)."""
    base = ["merge", *map(str, edges), "--out", str(tmp_path / "g.fedrc"),
            "--base", str(edges[0])]
    _refused([*base, "--robust", rule, option, value], 2, words)
    config = tmp_path / "merge.toml"
    config.write_text(f'robust = "{rule}"\n{option[2:].replace("-", "_")} = {value}\n')
    _refused([*base, "--config", str(config)], 2, words)
    assert not (tmp_path / "g.fedrc").exists()


def test_a_manifest_carries_its_robust_rule_and_an_older_one_has_none() -> None:
    from fedrc_edge.formats.federation import Rules

    rules = Rules(3, robust={"rule": "trimmed-mean", "trim_beta": 0.25})
    assert Rules.from_json(rules.to_json()) == rules
    old = Rules(3).to_json()
    assert "robust" not in old and Rules.from_json(old).robust is None


def test_init_seed_and_input_size(tmp_path: Path) -> None:
    base = ["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11"]
    _refused([*base, "--seed", "99999999999999999999", "--out", str(tmp_path / "a.fedrc")], 2,
             "--seed must be an integer")
    _refused([*base, "--input-size", "8192x8192", "--out", str(tmp_path / "b.fedrc")], 2,
             "--input-size: 8192x8192 is 67108864 pixels, over the limit of 4194304")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("url, words", [
    ("memory://x/g.fedrc", "memory:// is not a storage this tool reads or writes"),
    ("local:///tmp/g.fedrc", "local:// is not a storage"),
    ("S3://bucket/g.fedrc", "schemes are lowercase: s3://"),
    ("ftp:///g.fedrc", "ftp:// is not a storage"),
    ("github://g.fedrc", "github:// is not a storage"),
])
def test_unsupported_schemes_are_refused_as_typed(tmp_path: Path, url: str, words: str) -> None:
    _refused(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11", "--out",
              url], 2, words)
    assert not Path("/tmp/g.fedrc").exists()


def test_a_storage_option_the_backend_refuses_is_wrong_use(
        monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("s3fs", reason="s3fs is in the test extras")
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "x")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "y")
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")  # nothing is sent anyway
    monkeypatch.setenv(backends.OPTIONS_ENV, "")  # --storage-option sets it: restored after
    for option in ("endpoint_url=123", 'client_kwargs={"x": 1}'):
        _refused(["--storage-option", option, "inspect", "s3://bucket/g.fedrc"], 2,
                 "the s3:// backend refuses the storage options")


def test_config_files_are_bounded_regular_files_given_once(tmp_path: Path, g0: Path,
                                                           example_logs: Path) -> None:
    ingest = ["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "a",
              "--out", str(tmp_path / "e.fedrc")]
    _refused([*ingest, "--config", "/dev/zero"], 3, "/dev/zero: the config file is not a "
             "regular file")
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    _refused([*ingest, "--config", str(fifo)], 3, "fifo.toml: the config file is not a regular")
    big = tmp_path / "big.toml"
    with open(big, "wb") as fh:
        fh.truncate((16 << 20) + 1)
    _refused([*ingest, "--config", str(big)], 3, "too large for a config file")
    good = tmp_path / "good.toml"
    good.write_text("local_steps = 1\n")
    _refused([*ingest, "--config", str(good), "--config", str(tmp_path / "missing.toml")], 2,
             "--config is given more than once")
    assert not (tmp_path / "e.fedrc").exists()


def test_a_fifo_under_a_temp_name_does_not_hang_the_sweep(tmp_path: Path) -> None:
    """A FIFO planted where a dead writer's temp file would be: the sweep before the next
    write leaves it alone instead of blocking on it."""
    out = tmp_path / "g0.fedrc"
    fifo = tmp_path / ".g0.fedrc.planted.tmp"
    os.mkfifo(fifo)
    result: list[int] = []
    t = threading.Thread(target=lambda: result.append(main([
        "init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11", "--input-size",
        "32x32", "--out", str(out)])), daemon=True)
    t.start()
    t.join(120)  # a hang bound, not a measurement
    if t.is_alive():  # unblock the thread so the test run can end
        with open(fifo, "wb"):
            pass
        pytest.fail("the temp sweep blocked on a FIFO")
    assert result == [0] and out.is_file() and fifo.exists()


def _global_with(tmp_path: Path, name: str, **model: object) -> Path:
    h = header(kind="global", ident="cloud", round_=0)
    h["stats"], h["children"], h["base"] = None, [], None
    h["model"].update(model)
    tensors = model_tensors(0.5)
    if name == "negvar.fedrc":
        tensors["decoder.1.1.running_var"] = -tensors["decoder.1.1.running_var"]
    path = tmp_path / name
    safetensors.torch.save_file(tensors, str(path), metadata={"fedrc": json.dumps(h)})
    return path


def test_a_global_with_negative_running_var_is_refused_everywhere(tmp_path: Path,
                                                                  example_logs: Path) -> None:
    bad = _global_with(tmp_path, "negvar.fedrc")
    test = str(example_logs / "test")
    for argv in (["export", str(bad), "--torchscript", str(tmp_path / "m.pt")],
                 ["evaluate", str(bad), test],
                 ["predict", str(bad), test, "--out", str(tmp_path / "p.mcap")],
                 ["ingest", str(example_logs / "city-a"), "--base", str(bad), "--edge-id", "a",
                  "--out", str(tmp_path / "e.fedrc")]):
        _refused(argv, 3, "decoder.1.1.running_var", "negative running variance")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["negvar.fedrc"]


def test_a_huge_header_input_size_is_refused_before_any_allocation(tmp_path: Path,
                                                                   example_logs: Path) -> None:
    big = _global_with(tmp_path, "big.fedrc", input_size=[8192, 8192])
    test = str(example_logs / "test")
    for argv in (["export", str(big), "--torchscript", str(tmp_path / "m.pt")],
                 ["evaluate", str(big), test],
                 ["predict", str(big), test, "--out", str(tmp_path / "p.mcap")],
                 ["ingest", str(example_logs / "city-a"), "--base", str(big), "--edge-id", "a",
                  "--out", str(tmp_path / "e.fedrc")]):
        _refused(argv, 3, "model.input_size: 8192x8192 is 67108864 pixels, over the limit")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big.fedrc"]


@pytest.mark.parametrize("vehicle", ["veh\nforged line", "veh\x00nul", "v" * 10_000])
def test_bad_vehicle_ids_are_refused_before_training(tmp_path: Path, g0: Path,
                                                     vehicle: str) -> None:
    """Ids from a log's metadata record that no header can hold: refused right after the
    statistics pass, before any vehicle trains."""
    from mcap_ros2.writer import Writer

    from fedrc_edge.vehicle_logs.writer import IMAGE_MSGDEF

    log = tmp_path / "logs" / "veh" / "drive.mcap"
    log.parent.mkdir(parents=True)
    with open(log, "wb") as fh:
        w = Writer(fh)
        w._writer.add_metadata("fedrc", {"vehicle_id": vehicle, "label_space": "camvid11"})
        schema = w.register_msgdef("sensor_msgs/msg/Image", IMAGE_MSGDEF)
        for i in range(2):
            hdr = {"stamp": {"sec": i, "nanosec": 0}, "frame_id": ""}
            for topic, enc, ch, fill in (("/camera/image", "rgb8", 3, 40 + 50 * i),
                                         ("/camera/labels", "mono8", 1, 3)):
                w.write_message(topic, schema, {"header": hdr, "height": 4, "width": 4,
                                                "encoding": enc, "is_bigendian": 0,
                                                "step": 4 * ch,
                                                "data": bytes([fill + j % 7 for j in
                                                               range(16 * ch)])}, log_time=i)
        w.finish()
    code, lines = _run(["ingest", str(tmp_path / "logs"), "--base", str(g0), "--edge-id", "a",
                        "--local-steps", "1000000", "--out", str(tmp_path / "e.fedrc")])
    assert code == 3 and len(lines) == 1, lines
    assert "vehicle id" in lines[0] and "without control characters" in lines[0]
    assert len(lines[0]) < 600 and "\n" not in lines[0]
    assert not (tmp_path / "e.fedrc").exists()


def test_error_lines_are_capped_and_one_line() -> None:
    line = one_line("field: " + "x" * 50_000_000 + "\nforged: line")
    assert len(line) < 2100 and "\n" not in line
    assert "characters left out" in line and line.endswith("\\nforged: line")


def test_a_huge_field_in_an_error_is_not_printed_whole(tmp_path: Path, g0: Path,
                                                       example_logs: Path) -> None:
    """An edge whose strategy name is 20 MB: merge refuses it in one line of a bounded
    length, however much of the file the message would quote."""
    h = header(strategy="x" * 20_000_000)
    e = tmp_path / "e.fedrc"
    safetensors.torch.save_file(model_tensors(1.0), str(e), metadata={"fedrc": json.dumps(h)})
    code, lines = _run(["merge", str(e), "--out", str(tmp_path / "g.fedrc")])
    assert code == 3 and len(lines) == 1 and len(lines[0]) < 2200, (code, len(lines[0]))
    assert "characters left out" in lines[0]
