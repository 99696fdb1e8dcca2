"""Using a checkpoint: evaluate it, predict with it, export its model, inspect a file."""
