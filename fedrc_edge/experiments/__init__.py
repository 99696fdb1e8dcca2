"""Experiments: `fedrc simulate` and its typed records, `fedrc report`, lying edges,
synthetic logs and `fedrc demo`."""
