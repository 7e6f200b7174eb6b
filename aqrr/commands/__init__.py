"""The command line (`aqrr ...`) and the commands behind it: cartpole, smoke (the benchmarks: aqrr.bench)."""
