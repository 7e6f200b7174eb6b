"""Learning: the config and its variants, networks, replay, the Learner, the training loop and its workers,
and the run directory they write."""
