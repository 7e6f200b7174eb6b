"""Whether a bench run's figures can be trusted (two checks on the matmul reference: did extra threads scale,
did the host keep its speed) and what the figures say about the learner's targets (aqrr.bench.targets)."""

from __future__ import annotations

from aqrr.bench.targets import target

SHARED_CORES_SCALING = 0.8
"""Below this fraction of its extra threads (1.6× for two threads over one), the multi-thread matmul reference
says the cores were not all ours. With both cores free, two threads run close to twice as fast as one, or
faster; with the second core shared with other work, only about a third faster. 0.8 lies between the two
with room on either side (the runs behind both: docs/bench-runs.csv)."""


def shared_cores_warning(reference: dict[int, float], threads: dict[int, int]) -> str | None:
    """A one-line warning when the matmul reference with more threads ran less than SHARED_CORES_SCALING of
    the threads' ratio faster than with the fewest (`reference` and `threads` keyed by worker count, as in
    run_bench), else None. Then the workers' rates are unreliable, and their FLOP utilisation, against a
    reference slowed the same way, flatters them."""
    lo = min(threads)
    for w in sorted(threads):
        ratio, expected = reference[w] / reference[lo], threads[w] / threads[lo]
        if expected > 1 and ratio < SHARED_CORES_SCALING * expected:
            return (
                f"warning: with {threads[w]} threads the matmul reference ran {ratio:.2f}x as fast as with "
                f"{threads[lo]} (below {SHARED_CORES_SCALING * expected:.2f}x): the cores "
                f"look shared with other work, so the {w}-worker figures are unreliable and their FLOP "
                "utilisation reads high"
            )
    return None


HOST_DRIFT_LIMIT = 0.8
"""Below this ratio of the lower to the higher of a reference's start and end measurements, the host's speed
changed during the run. A steady host stays above it; a host that slows down or speeds up by a fifth or more
moves the ratio between two rows timed at different points of the run by as much, and the targets are such
ratios. A host can slow down while both cores still scale, so shared_cores_warning does not catch this
(the runs: docs/bench-runs.csv)."""


def host_drift_warning(start: dict[int, float], end: dict[int, float], threads: dict[int, int]) -> str | None:
    """A one-line warning when a matmul reference read less than HOST_DRIFT_LIMIT at one end of the run of
    what it read at the other (`start`, `end` and `threads` keyed by worker count, as in run_bench), else
    None. Then rows timed at different points of the run do not compare, nor do the ratios between them."""
    for w in sorted(threads):
        ratio = end[w] / start[w]
        if min(ratio, 1 / ratio) < HOST_DRIFT_LIMIT:
            return (
                f"warning: with {threads[w]} thread{'s' * (threads[w] > 1)} the matmul reference ran "
                f"{ratio:.2f}x as fast at the end of the run as at its start (outside "
                f"{HOST_DRIFT_LIMIT:.2f}x to {1 / HOST_DRIFT_LIMIT:.2f}x): the host's speed changed during "
                "the run, so its rows and the ratios between them are unreliable"
            )
    return None


LEARNER_TARGETS = tuple(target(n) for n in ("over_e1", "over_sb3", "flop_utilization"))
"""The targets read off `aqrr` at E = 100 with the most workers measured."""


def target_verdicts(report: dict, workers: int, quick: bool = False) -> list[dict]:
    """Each of LEARNER_TARGETS read off a finished `report` for `aqrr` at E = 100 with `workers` processes:
    the value (the medians' ratio, or the row's FLOP utilisation), for the ratios also the median of the
    rounds' ratios, and whether each reaches the threshold (None where it was not measured, e.g. SB3 not
    installed). A --quick run, or one with `cores_look_shared` or `host_speed_changed` set, is marked not
    `counted`: the first is a sanity check, not a measurement, and the others' rows do not compare."""
    suffix = "" if workers == 1 else f"_workers{workers}"
    row = next(
        (r for r in report["results"] if (r["preset"], r["seeds"], r["workers"]) == ("aqrr", 100, workers)),
        None,
    )
    counted = not (quick or report["cores_look_shared"] or report["host_speed_changed"])
    verdicts = []
    for t in LEARNER_TARGETS:
        name = t.name
        if name == "flop_utilization":
            value, of_rounds = (row["flop_utilization"] if row else None), None
        else:
            value = report.get(f"aqrr_e100{suffix}_{name}")
            of_rounds = report.get(f"aqrr_e100{suffix}_{name}_median_of_rounds")
        verdicts.append(
            {
                "target": name,
                "workers": workers,
                "at_least": t.threshold,
                "value": value,
                "met": t.met(value),
                "median_of_rounds": of_rounds,
                "met_by_median_of_rounds": t.met(of_rounds),
                "counted": counted,
            }
        )
    return verdicts
