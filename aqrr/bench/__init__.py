"""The benchmarks: `aqrr bench` (the learner), the env's and the sweep's (docs/speed.md)."""
