"""Every registered model's state-dict tensors, shipped as a table (``tensor_table.json``),
so that checking a checkpoint's tensors against its model needs neither torch nor a build
of the model (on the meta device that took 30-50 ms of every `merge` started afresh, a
twentieth of merging two ResNet-50 edges).

The table is written by ``scripts/write_tensor_table.py`` from the models themselves
(``build.tensor_specs``) and records the sha256 of the sources that define them and the
torch release it was built with; it is used only while both are this installation's, and
the build is the answer otherwise. A class count is stored as the word ``classes``.
"""

from __future__ import annotations

import hashlib
import json
import sys
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
TABLE = HERE / "tensor_table.json"
SOURCES = ("registry.py", "resnet.py", "deeplab.py", "build.py")  # what defines the tensors
CLASSES = "classes"  # a dimension that is the model's class count
FIRST, SECOND = 19, 23  # the class counts the table is read off (a dimension that follows)

Specs = dict[str, tuple[bool, tuple[int, ...]]]


def sources_sha256() -> str:
    """One sha256 over the model sources' names and bytes."""
    h = hashlib.sha256()
    for name in SOURCES:
        data = (HERE / name).read_bytes()
        h.update(f"{name}\0{len(data)}\0".encode())
        h.update(data)
    return h.hexdigest()


def torch_release() -> str:
    """``major.minor`` of the installed torch (the module's own version once imported;
    empty where no distribution says it, so that no table is taken for it)."""
    module = sys.modules.get("torch")
    try:
        version = str(module.__version__) if module is not None else metadata.version("torch")
    except metadata.PackageNotFoundError:
        return ""
    return ".".join(version.split("+")[0].split(".")[:2])


def table_text(models: list[str]) -> str:
    """The table's JSON: each model's tensors read off two builds with different class
    counts (needs torch: ``build.tensor_specs``)."""
    from .build import tensor_specs

    table: dict[str, list[list[Any]]] = {}
    for name in models:
        first, second = tensor_specs(name, FIRST), tensor_specs(name, SECOND)
        assert first.keys() == second.keys()
        rows = []
        for tensor, (floating, shape) in first.items():
            other = second[tensor][1]
            dims: list[int | str] = [
                CLASSES if (a, b) == (FIRST, SECOND) else a for a, b in zip(shape, other,
                                                                             strict=True)]
            assert all(a == b or d == CLASSES for a, b, d in zip(shape, other, dims,
                                                                 strict=True))
            rows.append([tensor, floating, dims])
        table[name] = rows
    head = {"sources_sha256": sources_sha256(), "torch": torch_release()}
    listed = ",\n".join(f"{json.dumps(name)}: [\n" + ",\n".join(json.dumps(r) for r in rs)
                        + "]" for name, rs in table.items())
    return json.dumps(head)[:-1] + ', "models": {\n' + listed + "}}\n"  # a tensor a line


@lru_cache(maxsize=1)
def _current() -> dict[str, list[list[Any]]] | None:
    """The shipped table's models, or None when it is absent or was built from other
    sources or another torch release."""
    try:
        doc = json.loads(TABLE.read_text())
    except FileNotFoundError:
        return None
    if doc.get("sources_sha256") != sources_sha256() or doc.get("torch") != torch_release():
        return None
    models: dict[str, list[list[Any]]] = doc["models"]
    return models


@lru_cache(maxsize=8)
def shipped_specs(name: str, num_classes: int) -> Specs | None:
    """A model's tensors from the shipped table (None: not there, or the table is not this
    installation's); cached: treat the result as read-only."""
    models = _current()
    rows = None if models is None else models.get(name)
    if rows is None:
        return None
    return {tensor: (floating, tuple(num_classes if d == CLASSES else d for d in dims))
            for tensor, floating, dims in rows}
