"""`aqrr sweep`: a grid of training cells from a SPEC, run on Ray (docs/sweep.md)."""
