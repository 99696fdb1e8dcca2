"""The wheel carries what an installed tool needs: schema, the models' tensor table and
example logs (for `demo`)."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_contents(tmp_path: Path) -> None:
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(tmp_path), str(ROOT)], check=True,
                   capture_output=True, timeout=300)
    wheel = next(tmp_path.glob("fedrc_edge-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "fedrc_edge/schemas/checkpoint.schema.json" in names
    assert "fedrc_edge/models/tensor_table.json" in names  # the merge's check, unbuilt
    logs = {n for n in names if n.startswith("fedrc_edge/data/example_logs/")}
    assert len(logs) == 6 and all(n.endswith(".mcap") for n in logs)
    assert not any(n.startswith("tests/") for n in names)
    entry = [n for n in names if n.endswith("entry_points.txt")]
    text = zipfile.ZipFile(wheel).read(entry[0]).decode()
    assert "fedrc = fedrc_edge.cli:run" in text
