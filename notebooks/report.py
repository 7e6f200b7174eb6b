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
# # The study report
#
# Reads every run under `runs`, writes the tables (Markdown + CSV), figures (PNG), the HTML of each
# executed train notebook and `README.md` into `out`, and shows the main results here.

# %%
import os
import time
from pathlib import Path

import yaml
from IPython.display import Markdown, display

from aqrr.learning import variants
from aqrr.study.options import Options
from aqrr.study.reproduction import moving
from aqrr.study.reproduction.report import write_reproduction_report
from aqrr.study.verdicts import Rules
from aqrr.world.scenarios import SCENARIOS, study_scenarios

# %% tags=["parameters"]
runs = "runs"  # the study folder: <runs>/<scenario>/<variant>/ and <runs>/<scenario>/<variant>.ipynb
out = "reports"
last_episodes = 10  # return, steps and reward per step are taken over the last episodes of each training
n_resamples = 5000  # bootstrap resamples per interval
bootstrap_seed = 0
random_maps_shown = 6  # held-out random maps drawn in the paths figure (the paper's Fig. 10 has six)
params_file = "params.yaml"  # its `verdicts` (margins, level, test resamples) and `moving` (the family)

# %%
started = time.time()
params = yaml.safe_load(Path(params_file).read_text())
opt = Options(
    last=int(last_episodes),
    n_resamples=int(n_resamples),
    seed=int(bootstrap_seed),
    rules=Rules.from_params(params["verdicts"]),
    random_maps_shown=int(random_maps_shown),
)
family = moving.family_from_params(params.get("moving"))
readme = write_reproduction_report(runs, out, opt, started=started, moving_family=family)
print(f"wrote {readme} in {time.time() - started:.1f} s")

# %% [markdown]
# ## Tables 2 and 3 beside the paper, greedy evaluation by detour, the claims, the moving obstacles

# %%
tables = Path(out, "tables")
names = [SCENARIOS[s].table_name for s in study_scenarios()] + [f"improvement_over_{variants.BASELINE}"]
# The detour tables exist only where a scenario's greedy evaluation runs on many maps.
names += ["greedy_by_detour_paired", "claims", "moving_leads"]
for name in names:
    if (tables / f"{name}.md").exists():
        display(Markdown(f"### {name}\n\n" + (tables / f"{name}.md").read_text()))

# %% [markdown]
# ## Figures

# %%
# Linked, not embedded: the PNGs are committed beside the report, and embedding them made this notebook's
# HTML (out/notebooks/report.html) 2 MB of copies. The links are relative to that HTML, not to this notebook.
for png in sorted(Path(out, "figures").glob("*.png")):
    display(Markdown(f"**{png.name}**\n\n![{png.stem}]({os.path.relpath(png, Path(out, 'notebooks'))})"))
