"""How work runs and stops: progress and warnings on stderr, Ctrl-C and SIGTERM, the
pollers' loop, where per-item work runs, and TensorBoard event files."""
