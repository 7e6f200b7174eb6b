"""The sensitivity study: its questions, the sweeps' cells, the answers and the report
(reports/sensitivity.md).
"""
