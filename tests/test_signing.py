"""Signed checkpoints: keys, the signed flow through the CLI, rosters, and every refusal.

The signature is checked here by a verifier written from formats/checkpoint.md §7 with the
official safetensors reader and `cryptography` directly, not by the product's own code.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
from pathlib import Path

import pytest
import safetensors
import safetensors.torch
import torch
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from fedrc_edge.cli import main
from fedrc_edge.cloud.cloud_round import MergeOptions, merge
from fedrc_edge.errors import FedrcError
from fedrc_edge.formats.checkpoint import write_checkpoint
from fedrc_edge.formats.signing import TrustError, load_roster, load_signing_key

from .helpers import header, model_tensors

DOMAIN = b"fedrc-checkpoint-signature-v1\x00"  # formats/checkpoint.md §7


def spec_verify(path: Path) -> str:
    """An independent verifier, from the spec: returns the signer's fingerprint."""
    data = path.read_bytes()
    with safetensors.safe_open(str(path), "pt") as f:
        meta = json.loads(f.metadata()["fedrc"])
        sig_tensor = f.get_tensor("__fedrc__.signature")
    signer = meta["signer"]
    assert signer["algorithm"] == "ed25519"
    raw = bytes.fromhex(signer["public_key"])
    assert hashlib.sha256(raw).hexdigest() == signer["fingerprint"]
    sig = data[-64:]
    assert bytes(sig_tensor.numpy().tobytes()) == sig  # the last tensor is the signature
    Ed25519PublicKey.from_public_bytes(raw).verify(sig, DOMAIN + hashlib.sha256(
        data[:-64]).digest())
    return str(signer["fingerprint"])


def _keys(tmp_path: Path, name: str) -> Path:
    assert main(["keys", "new", "--out", str(tmp_path / "keys" / name)]) == 0
    return tmp_path / "keys" / f"{name}.key"


@pytest.fixture
def keys(tmp_path: Path) -> dict[str, Path]:
    (tmp_path / "keys").mkdir()
    return {n: _keys(tmp_path, n) for n in ("cloud", "a", "b")}


def _fp(pub: Path) -> str:
    key = serialization.load_pem_public_key(pub.read_bytes())
    assert isinstance(key, Ed25519PublicKey)
    raw = key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()


def test_keys_new_and_show(tmp_path: Path, keys: dict[str, Path],
                           capsys: pytest.CaptureFixture[str]) -> None:
    key, pub = keys["a"], keys["a"].with_suffix(".pub")
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    assert b"BEGIN PRIVATE KEY" in key.read_bytes() and b"BEGIN PUBLIC KEY" in pub.read_bytes()
    capsys.readouterr()
    assert main(["keys", "show", str(pub), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["fingerprint"] == f"sha256:{_fp(pub)}"
    assert main(["keys", "show", str(key)]) == 0  # the public half of a private key
    assert capsys.readouterr().out.startswith(f"sha256:{_fp(pub)}")
    assert main(["keys", "new", "--out", str(tmp_path / "keys" / "a")]) == 3  # no clobber
    os.chmod(key, 0o644)
    with pytest.raises(FedrcError, match="readable by others"):
        load_signing_key(key)


def _edge(tmp_path: Path, ident: str, key: Path | None, scale: float = 1.0,
          file: str | None = None, **kw: object) -> Path:
    p = tmp_path / (file or f"{ident}.fedrc")
    write_checkpoint(p, header(ident=ident, **kw), model_tensors(scale), force=True,
                     sign_key=load_signing_key(key) if key else None)
    return p


def test_signature_covers_every_byte_and_verifies_independently(
        tmp_path: Path, keys: dict[str, Path]) -> None:
    e = _edge(tmp_path, "a", keys["a"])
    assert spec_verify(e) == _fp(keys["a"].with_suffix(".pub"))
    official = safetensors.torch.load_file(str(e))  # any safetensors reader still opens it
    assert official["__fedrc__.signature"].dtype == torch.uint8
    roster = tmp_path / "roster.toml"
    roster.write_text('a = "keys/a.pub"\n')
    out = tmp_path / "g.fedrc"
    data = e.read_bytes()
    # flip one byte in the header, in the middle of the tensors, and in the signature
    header_len = int.from_bytes(data[:8], "little")
    for pos in (8 + header_len // 2, len(data) // 2, len(data) - 10):
        bad = bytearray(data)
        bad[pos] ^= 0x01
        f = tmp_path / f"flip-{pos}.fedrc"
        f.write_bytes(bytes(bad))
        with pytest.raises(FedrcError) as info:
            merge([f], out, MergeOptions(roster=load_roster(roster)))
        assert "flip" in str(info.value) and not out.exists()


def test_roster_refusals(tmp_path: Path, keys: dict[str, Path],
                         capsys: pytest.CaptureFixture[str]) -> None:
    roster = tmp_path / "roster.toml"
    fp_b = _fp(keys["b"].with_suffix(".pub"))
    roster.write_text(f'a = "keys/a.pub"\nb = "sha256:{fp_b}"\n')
    good_a, good_b = _edge(tmp_path, "a", keys["a"]), _edge(tmp_path, "b", keys["b"], 2.0)
    out = tmp_path / "g.fedrc"
    cases = {
        "unsigned": _edge(tmp_path, "a", None, file="unsigned.fedrc"),
        "unknown-signer": _edge(tmp_path, "b", keys["cloud"], file="unknown.fedrc"),
        "wrong-signer": _edge(tmp_path, "b", keys["a"], file="b-signed-by-a.fedrc"),
    }
    for kind, bad in cases.items():
        others = [good_b] if kind == "unsigned" else [good_a]
        with pytest.raises(TrustError) as info:
            merge([bad, *others], out, MergeOptions(roster=load_roster(roster)))
        assert info.value.kind == kind and str(bad) in str(info.value)
        assert not out.exists()
    capsys.readouterr()
    assert main(["merge", str(good_a), str(good_b), "--out", str(out),
                 "--trusted-keys", str(roster), "--sign-key", str(keys["cloud"])]) == 0
    assert "unsigned" not in capsys.readouterr().err
    assert spec_verify(out) == _fp(keys["cloud"].with_suffix(".pub"))
    # a folder of ID.pub files is a roster too
    folder = tmp_path / "pubs"
    folder.mkdir()
    (folder / "a.pub").write_bytes(keys["a"].with_suffix(".pub").read_bytes())
    assert load_roster(folder).fingerprints == {"a": _fp(keys["a"].with_suffix(".pub"))}


def test_without_a_roster_unsigned_edges_merge_with_a_warning(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a, b = _edge(tmp_path, "a", None), _edge(tmp_path, "b", None, 2.0)
    assert main(["merge", str(a), str(b), "--out", str(tmp_path / "g.fedrc")]) == 0
    err = capsys.readouterr().err
    assert "warning: accepted 2 unsigned edge(s) without a roster (a, b)" in err


def test_signed_flow_end_to_end(tmp_path: Path, keys: dict[str, Path], example_logs: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    """init (cloud key) -> ingest checks the base and signs -> merge checks the roster ->
    inspect reports the signatures."""
    g0, e_a = tmp_path / "g0.fedrc", tmp_path / "a.fedrc"
    roster = tmp_path / "roster.toml"
    roster.write_text('cloud = "keys/cloud.pub"\ncity-a = "keys/a.pub"\n')
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x48", "--out", str(g0), "--sign-key",
                 str(keys["cloud"])]) == 0
    ingest = ["ingest", str(example_logs / "city-a"), "--base", str(g0), "--edge-id", "city-a",
              "--local-steps", "1", "--trusted-keys", str(roster)]
    assert main([*ingest, "--out", str(e_a), "--sign-key", str(keys["a"])]) == 0
    assert spec_verify(e_a) == _fp(keys["a"].with_suffix(".pub"))
    capsys.readouterr()
    assert main(["inspect", str(e_a), "--json"]) == 0
    sig = json.loads(capsys.readouterr().out)["signature"]
    assert sig == {"signed": True, "fingerprint": _fp(keys["a"].with_suffix(".pub")),
                   "valid": True, "reason": ""}
    assert main(["merge", str(e_a), "--out", str(tmp_path / "g1.fedrc"), "--base", str(g0),
                 "--trusted-keys", str(roster), "--sign-key", str(keys["cloud"])]) == 0
    # an unsigned base, or one the roster does not name as the cloud's, is refused at once
    unsigned = tmp_path / "g0-unsigned.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x48", "--out", str(unsigned)]) == 0
    capsys.readouterr()
    assert main([*ingest[:3], str(unsigned), *ingest[4:], "--out",
                 str(tmp_path / "x.fedrc")]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not signed" in err[0] and "g0-unsigned.fedrc" in err[0]
    assert not (tmp_path / "x.fedrc").exists()
    # inspect tells a changed file
    bad = bytearray(e_a.read_bytes())
    bad[len(bad) // 2] ^= 0xFF
    (tmp_path / "bad.fedrc").write_bytes(bytes(bad))
    assert main(["inspect", str(tmp_path / "bad.fedrc")]) == 0
    assert "INVALID (the signature does not match the file's bytes)" in capsys.readouterr().out


def _snapshot(folder: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_tampered_signed_global_is_refused_wherever_it_is_read(
        tmp_path: Path, keys: dict[str, Path], example_logs: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    """One byte flipped in a cloud-signed global: `inspect` reports it, and evaluate,
    predict, export and ingest refuse it (exit 3, one line naming the file), writing
    nothing."""
    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x48", "--out", str(g0), "--sign-key",
                 str(keys["cloud"])]) == 0
    bad = bytearray(g0.read_bytes())
    bad[-200] ^= 0x01  # a tensor byte
    tampered = tmp_path / "tampered.fedrc"
    tampered.write_bytes(bytes(bad))
    before = _snapshot(tmp_path)
    test = str(example_logs / "test")
    for argv in (["evaluate", str(tampered), test],
                 ["predict", str(tampered), test, "--out", str(tmp_path / "p.mcap")],
                 ["export", str(tampered), "--torchscript", str(tmp_path / "m.pt")],
                 ["ingest", str(example_logs / "city-a"), "--base", str(tampered),
                  "--edge-id", "a", "--out", str(tmp_path / "e.fedrc")]):
        capsys.readouterr()
        assert main(argv) == 3, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"error: {tampered}: signature check failed: the signature does not "
                       "match the file's bytes"], (argv, err)
    assert _snapshot(tmp_path) == before


def test_a_base_must_be_signed_by_the_cloud_key(
        tmp_path: Path, keys: dict[str, Path], example_logs: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    """An edge's key signing a `kind: global, id: city-a` file with zeroed weights: ingest,
    evaluate, predict and export with the roster refuse it as the wrong signer."""
    roster = tmp_path / "roster.toml"
    roster.write_text('cloud = "keys/cloud.pub"\ncity-a = "keys/a.pub"\ncity-b = "keys/b.pub"\n')
    forged = tmp_path / "forged.fedrc"
    h = header(kind="global", ident="city-a", round_=0, n=10)
    h["stats"], h["children"], h["base"] = None, [], None
    write_checkpoint(forged, h, model_tensors(0.0), force=True,
                     sign_key=load_signing_key(keys["a"]))
    test = str(example_logs / "test")
    for argv in (["ingest", str(example_logs / "city-b"), "--base", str(forged), "--edge-id",
                  "city-b", "--out", str(tmp_path / "e.fedrc")],
                 ["evaluate", str(forged), test],
                 ["predict", str(forged), test, "--out", str(tmp_path / "p.mcap")],
                 ["export", str(forged), "--torchscript", str(tmp_path / "m.pt")]):
        capsys.readouterr()
        assert main([*argv, "--trusted-keys", str(roster)]) == 3, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "claims id 'cloud' but is signed with the key of 'city-a'" \
            in err[0] and str(forged) in err[0], (argv, err)
    assert not any((tmp_path / n).exists() for n in ("e.fedrc", "p.mcap", "m.pt"))


def test_one_key_for_two_ids_is_refused(tmp_path: Path, keys: dict[str, Path],
                                        capsys: pytest.CaptureFixture[str]) -> None:
    """A roster giving city-a's key to city-b too would let city-a merge as city-b."""
    roster = tmp_path / "roster.toml"
    roster.write_text('cloud = "keys/cloud.pub"\ncity-a = "keys/a.pub"\ncity-b = "keys/a.pub"\n')
    with pytest.raises(FedrcError, match="is registered for both 'city-a' and 'city-b'"):
        load_roster(roster)
    b = tmp_path / "b.fedrc"
    write_checkpoint(b, header(ident="city-b"), model_tensors(1.0), force=True,
                     sign_key=load_signing_key(keys["a"]))
    capsys.readouterr()
    assert main(["merge", str(b), "--out", str(tmp_path / "g.fedrc"), "--trusted-keys",
                 str(roster)]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is registered for both 'city-a' and 'city-b'" in err[0], err
    assert not (tmp_path / "g.fedrc").exists()


def test_a_misplaced_signature_tensor_is_not_unsigned(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    """A `__fedrc__.signature` tensor that is not last (written by safetensors itself, which
    orders tensors by name) is refused, never read as an unsigned file."""
    tensors = model_tensors(1.0)
    # 64 bytes as float32: safetensors lays it out among the model's float tensors
    tensors["__fedrc__.signature"] = torch.zeros(16)
    e = tmp_path / "e.fedrc"
    safetensors.torch.save_file(tensors, str(e), metadata={"fedrc": json.dumps(header())})
    capsys.readouterr()
    assert main(["merge", str(e), "--out", str(tmp_path / "g.fedrc")]) == 3
    err = capsys.readouterr().err
    assert "the signature tensor is not the last tensor" in err, err
    assert main(["inspect", str(e)]) == 0  # a report says so, and refuses nothing
    assert "signed    no (the signature tensor is not the last" in capsys.readouterr().out


def test_keys_new_makes_its_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The README's first signed-flow command in a fresh folder: `keys/` does not exist."""
    monkeypatch.chdir(tmp_path)
    assert main(["keys", "new", "--out", "keys/cloud"]) == 0
    assert (tmp_path / "keys" / "cloud.key").is_file()
    assert stat.S_IMODE((tmp_path / "keys" / "cloud.key").stat().st_mode) == 0o600
    (tmp_path / "file").write_text("x")
    assert main(["keys", "new", "--out", "file/cloud"]) == 3


def test_the_readme_roster_example_is_valid_toml(tmp_path: Path) -> None:
    import re
    import tomllib

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = readme.split("# roster.toml at the cloud", 1)[1].split("\n\n", 1)[0]
    cloud, edge = block.split("# roster.toml at each edge:")
    for part in (cloud, edge):
        text = "\n".join(re.sub(r"^\s*#\s*", "", ln) for ln in part.splitlines()[1:])
        assert tomllib.loads(text)  # each roster, copied as printed, parses
