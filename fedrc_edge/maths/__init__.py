"""Pure maths, no I/O: the paper's Gaussians and weights (Eqs. 6-9, 14-15), the metrics,
rounds-to-target, label spaces, resizing and the range checks of option values."""
