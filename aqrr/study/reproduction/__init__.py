"""The reproduction study: the paper's claims tested on the main study's trainings (reports/README.md)."""
