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
# # The sensitivity report
#
# Reads every cell of the sensitivity sweeps under `runs` (`<runs>/<sweep>/<cell>/`, written by
# `aqrr sweep`), writes `out/sensitivity.md` with its tables (Markdown + CSV) and figures (PNG) under
# `out/sensitivity/`, and shows the closing verdicts here. The questions are declared in
# `aqrr/study/sensitivity/questions.py`, their answers computed in `aqrr/study/sensitivity/answers.py`.

# %%
import time
from pathlib import Path

import yaml
from IPython.display import Markdown, display

from aqrr.study.options import Options
from aqrr.study.sensitivity.report import write_sensitivity_report
from aqrr.study.verdicts import Rules

# %% tags=["parameters"]
runs = "runs/sensitivity"  # the sweeps' folder: <runs>/<sweep>/<cell>/
out = "reports"
last_episodes = 10  # measures over the last episodes of each training, as in the main report
n_resamples = 5000  # bootstrap resamples per interval
bootstrap_seed = 0
params_file = "params.yaml"  # its `verdicts` section: margins, level, test resamples

# %%
started = time.time()
opt = Options(
    last=int(last_episodes),
    n_resamples=int(n_resamples),
    seed=int(bootstrap_seed),
    rules=Rules.from_params(yaml.safe_load(Path(params_file).read_text())["verdicts"]),
)
report = write_sensitivity_report(runs, out, opt, started=started)
print(f"wrote {report} in {time.time() - started:.1f} s")

# %% [markdown]
# ## What explains AQRR's gain

# %%
text = Path(report).read_text()
display(Markdown(text[text.index("## What explains") : text.index("<a id=")]))
