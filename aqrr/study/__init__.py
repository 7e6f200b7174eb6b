"""The study: greedy evaluation, statistics, tables and claims, figures, recordings and the report."""
