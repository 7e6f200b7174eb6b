"""Hypothesis runs derandomized: the same examples on every run and every machine, so a property test fails
for a reason that replays, never by one CI run's draw. `HYPOTHESIS_PROFILE=explore` draws afresh."""

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None)
settings.register_profile("explore", settings.get_profile("default"))
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
