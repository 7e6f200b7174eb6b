"""The command line (`aqrr ...`) and the commands behind it: bench, envbench, cartpole, smoke."""
