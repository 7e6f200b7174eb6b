# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: tags,-all
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.6
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # The tuning report
#
# Reads both sweeps of the tuning study under `runs` (`<runs>/tuning/<cell>/` and `<runs>/judging/<cell>/`,
# written by `aqrr sweep`) and the chosen settings, writes `out/tuning.md` with its tables (Markdown + CSV)
# and figures (PNG) under `out/tuning/`, and shows the answer here. The protocol is params.yaml's `tuning`
# (`aqrr/study/tuning/protocol.py`); the comparisons are computed in `aqrr/study/tuning/results.py`.

# %%
import time
from pathlib import Path

import yaml
from IPython.display import Markdown, display

from aqrr.study.options import Options
from aqrr.study.tuning.protocol import from_params
from aqrr.study.tuning.report import write_tuning_report
from aqrr.study.verdicts import Rules

# %% tags=["parameters"]
runs = "runs/tuning"  # the sweeps' folder
chosen = "reports/tuning/chosen.yaml"  # the tuning_choice stage's output
out = "reports"
last_episodes = 10  # measures over the last episodes of each training, as in the main report
n_resamples = 5000  # bootstrap resamples per interval
bootstrap_seed = 0
params_file = "params.yaml"  # its `tuning` (the protocol) and `verdicts` (margins, level, test resamples)

# %%
started = time.time()
params = yaml.safe_load(Path(params_file).read_text())
opt = Options(
    last=int(last_episodes),
    n_resamples=int(n_resamples),
    seed=int(bootstrap_seed),
    rules=Rules.from_params(params["verdicts"]),
)
report = write_tuning_report(
    runs, yaml.safe_load(Path(chosen).read_text()), from_params(params), out, opt, started=started
)
print(f"wrote {report} in {time.time() - started:.1f} s")

# %% [markdown]
# ## The answer

# %%
text = Path(report).read_text()
display(Markdown(text[text.index("## The answer") : text.index("## What this means")]))
