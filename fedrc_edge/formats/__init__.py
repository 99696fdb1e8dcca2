"""The files this tool writes and reads (normative specs in the repository's `formats/`):
`.fedrc` checkpoints (`checkpoint`, with the typed header in `header`), the bounded
safetensors container (`safetensors_io`), Ed25519 signatures and rosters (`signing`), and
provenance records (`provenance`)."""
