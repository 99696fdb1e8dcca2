"""`--config FILE.toml` for init, ingest and merge (command-line flags win), and the schemas
that refuse unknown keys in config, experiment and partition files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fedrc_edge.cli import main
from fedrc_edge.formats.checkpoint import read_header


def _err(capsys: pytest.CaptureFixture[str]) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


def test_config_files_set_options_and_flags_win(tmp_path: Path, example_logs: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "init.toml").write_text('model = "deeplabv3plus-tiny"\nlabel_space = '
                                        '"camvid11"\ninput_size = "32x48"\nout = "g0.fedrc"\n')
    assert main(["init", "--config", str(tmp_path / "init.toml")]) == 0
    assert read_header(tmp_path / "g0.fedrc").to_json()["model"]["input_size"] == [32, 48]
    (tmp_path / "edge.toml").write_text(
        f'logdirs = ["{example_logs / "city-a"}"]\nbase = "g0.fedrc"\nedge_id = "city-a"\n'
        'local_steps = 1\nbatch_size = 4\nflip = true\n')
    out = tmp_path / "e.fedrc"
    assert main(["ingest", "--config", str(tmp_path / "edge.toml"), "--batch-size", "2",
                 "--out", str(out)]) == 0
    h = read_header(out).to_json()
    training = h["provenance"]["config"]["training"]
    assert (h["id"], training["batch_size"], training["local_steps"], training["flip"]) == (
        "city-a", 2, 1, True)  # batch size from the command line, the rest from the file
    (tmp_path / "cloud.toml").write_text('max_update_ratio = 5.0\n')
    assert main(["merge", str(out), f"--config={tmp_path / 'cloud.toml'}", "--out",
                 str(tmp_path / "g1.fedrc")]) == 0
    assert read_header(tmp_path / "g1.fedrc").provenance.config["max_update_ratio"] == 5
    (tmp_path / "bad.toml").write_text("local_step = 1\n")
    capsys.readouterr()
    assert main(["ingest", "--config", str(tmp_path / "bad.toml"), "--out", "x"]) == 3
    assert "unknown key 'local_step' (did you mean 'local_steps'?)" in _err(capsys)
    (tmp_path / "bad.toml").write_text('local_epochs = "two"\n')
    assert main(["ingest", "--config", str(tmp_path / "bad.toml"), "--out", "x"]) == 3
    assert "local_epochs: 'two' is not of type 'integer'" in _err(capsys)


def test_experiment_and_partition_files_refuse_unknown_keys(
        tmp_path: Path, example_logs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    exp = tmp_path / "exp.toml"
    exp.write_text(f'logs = "{example_logs}"\nout = "out"\nlocal_step = 1\n'
                   '[[strategy]]\nname = "fedavg"\n')
    capsys.readouterr()
    assert main(["simulate", str(exp)]) == 3
    assert "unknown key 'local_step' (did you mean 'local_steps'?)" in _err(capsys)
    exp.write_text(f'logs = "{example_logs}"\nout = "out"\n[[strategy]]\nname = "fedavg"\n'
                   'mu = 0.1\nlable = "x"\n')
    assert main(["simulate", str(exp)]) == 3
    assert "unknown key 'strategy.0.lable' (did you mean 'label'?)" in _err(capsys)
    part = tmp_path / "part.toml"
    part.write_text("vehicle_per_edge = 2\n")
    src = tmp_path / "camvid"
    src.mkdir()
    assert main(["import", "camvid", str(src), "--out", str(tmp_path / "logs"),
                 "--partition", str(part)]) == 3
    assert "unknown key 'vehicle_per_edge' (did you mean 'vehicles_per_edge'?)" in _err(capsys)


def test_every_algorithms_parameters_are_allowed_in_experiment_files() -> None:
    from fedrc_edge.experiments.simulation import experiment_schema

    props = experiment_schema()["properties"]["strategy"]["items"]["properties"]
    assert {"server_lr", "beta_1", "beta_2", "tau", "mu", "alpha", "beta", "max_grad_norm"} \
        <= set(props)
    assert props["control"] == {"enum": ["gradients", "option-ii"]}


@pytest.mark.parametrize("command", ["stats", "evaluate", "predict", "simulate"])
def test_every_command_with_options_takes_a_config(command: str, tmp_path: Path,
                                                   example_logs: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """`--config` on the reporting commands too: a misspelt key is refused by that
    command's own options (with a suggestion), and a good key takes effect."""
    from fedrc_edge.cli import main

    g0 = tmp_path / "g0.fedrc"
    assert main(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11",
                 "--input-size", "32x32", "--out", str(g0)]) == 0
    test = str(example_logs / "test")
    args = {"stats": [test], "evaluate": [str(g0), test],
            "predict": [str(g0), test, "--out", str(tmp_path / "p.mcap")],
            "simulate": [str(tmp_path / "exp.toml")]}[command]
    bad = tmp_path / "bad.toml"
    bad.write_text('devise = "cpu"\n' if command != "stats" else "worker = 2\n")
    capsys.readouterr()
    assert main([command, *args, "--config", str(bad)]) == 3
    err = capsys.readouterr().err
    assert "unknown key" in err and "did you mean" in err, err
    if command in ("evaluate", "predict"):
        good = tmp_path / "good.toml"
        good.write_text('label_space = "cityscapes-labelid"\n')  # not the model's space
        capsys.readouterr()
        code = main([command, *args, "--config", str(good), "--json"])
        out = capsys.readouterr()
        if command == "evaluate":
            assert code == 3 and "cityscapes-labelid" in out.err
        else:
            assert code == 0 and json.loads(out.out)["unscored"] > 0
