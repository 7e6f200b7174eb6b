"""The tuning study (issue: tuned against tuned): every method at its own best setting, chosen on some seeds
and judged on fresh ones. Its protocol is declared in params.yaml's `tuning` and read by `protocol`.
"""
