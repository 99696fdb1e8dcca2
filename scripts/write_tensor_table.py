"""Writes fedrc_edge/models/tensor_table.json: every registered model's state-dict tensors,
read off the models themselves, shipped so that checking a checkpoint against its model
builds nothing (``fedrc_edge.models.tensor_table``). Run after editing a model source or
moving to another torch release; tests/test_models.py fails until then.

    .venv/bin/python scripts/write_tensor_table.py
"""

from fedrc_edge.models import MODELS
from fedrc_edge.models.tensor_table import TABLE, table_text

TABLE.write_text(table_text(sorted(MODELS)))
print(f"wrote {TABLE}")
