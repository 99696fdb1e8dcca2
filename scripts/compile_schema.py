"""Writes fedrc_edge/formats/checkpoint_validator.py: the checkpoint header schema compiled
by fastjsonschema, shipped so that no command compiles it at start-up (60 ms). Run after
editing fedrc_edge/schemas/checkpoint.schema.json; tests/test_checkpoint.py fails until then.

    .venv/bin/python scripts/compile_schema.py
"""

from pathlib import Path

from fedrc_edge.formats.checkpoint import validator_source

out = Path(__file__).resolve().parents[1] / "fedrc_edge" / "formats" / "checkpoint_validator.py"
out.write_text(validator_source())
print(f"wrote {out}")
