"""The studies, on the trainings the train stages and sweeps leave behind.

The package's own modules are what every study shares: `stats` (interval estimates), `paired` (paired
comparisons over seeds), `trainings` (per-training measures), `options` (a report's options), `templating`
(a report's Markdown) and `machine`. Each study is a subpackage, `reproduction` and `sensitivity`; a study
imports the shared modules and `aqrr.evaluation`, `aqrr.learning` and `aqrr.world`, never another study,
and nothing a train stage runs imports a study (tests/test_layout.py).
"""
