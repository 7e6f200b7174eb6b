# The study: a train stage per (scenario, variant) and the report. `dvc repro` runs what is out of date.
# The scenarios and variants come from params.yaml (study.scenarios, study.variants), which a test holds
# equal to the registries (aqrr/world/scenarios.py, aqrr/learning/variants.py).
# Each train stage runs notebooks/train.py through papermill (the .py is converted on the fly).
# TQDM_MININTERVAL: one progress-bar update per 10 s, so a 10-minute stage does not store thousands of
# progress lines in its executed notebook and HTML.
stages:
  train:
    matrix:
      scenario: ${study.scenarios}
      variant: ${study.variants}
    cmd: >-
      mkdir -p runs/${item.scenario} metrics &&
      jupytext --to ipynb --output - notebooks/train.py
      | TQDM_MININTERVAL=10 papermill --no-progress-bar - runs/${item.scenario}/${item.variant}.ipynb
      -p scenario ${item.scenario} -p variant ${item.variant}
      -p seeds ${study.seeds} -p episodes ${study.episodes} -p device ${study.device}
      -p threads ${study.threads} -p workers ${study.workers}
      -p out runs/${item.scenario}/${item.variant}
      -p recording runs/${item.scenario}/${item.variant}.rrd
      -p metrics metrics/${item.scenario}-${item.variant}.json
      -p params_file params.yaml
      -p eval_maps ${eval.maps}
      -p trace_seeds ${trace.seeds} -p trace_episodes ${trace.episodes}
    # The folders a training runs (docs/study.md, "What a stage depends on"): editing a report never retrains.
    deps:
      - aqrr/__init__.py
      - aqrr/errors.py
      - aqrr/world
      - aqrr/learning
      - aqrr/evaluation
      - notebooks/train.py
    params:
      - study.seeds
      - study.episodes
      - study.device
      - study.threads
      - study.workers
      - config
      - eval
      - trace
    outs:
      - runs/${item.scenario}/${item.variant}
      - runs/${item.scenario}/${item.variant}.ipynb
      - runs/${item.scenario}/${item.variant}.rrd
    metrics:
      - metrics/${item.scenario}-${item.variant}.json:
          cache: false

  report:
    cmd: >-
      mkdir -p runs reports &&
      jupytext --to ipynb --output - notebooks/report.py
      | papermill --no-progress-bar - runs/report.ipynb
      -p runs runs -p out reports
      -p last_episodes ${report.last_episodes} -p n_resamples ${report.n_resamples}
      -p bootstrap_seed ${report.bootstrap_seed} -p random_maps_shown ${report.random_maps_shown}
      -p params_file params.yaml
      && jupyter nbconvert --to html --no-input --log-level WARN runs/report.ipynb --output-dir reports/notebooks
    deps:
      - aqrr
      - notebooks/report.py
      - runs/fixed/ddqn
      - runs/fixed/ms_ddqn
      - runs/fixed/ecms_ddqn
      - runs/fixed/avg_only
      - runs/fixed/redist_only
      - runs/fixed/prio_only
      - runs/fixed/aqrr
      - runs/random/ddqn
      - runs/random/ms_ddqn
      - runs/random/ecms_ddqn
      - runs/random/avg_only
      - runs/random/redist_only
      - runs/random/prio_only
      - runs/random/aqrr
      - runs/moving_fixed/ddqn
      - runs/moving_fixed/ms_ddqn
      - runs/moving_fixed/ecms_ddqn
      - runs/moving_fixed/avg_only
      - runs/moving_fixed/redist_only
      - runs/moving_fixed/prio_only
      - runs/moving_fixed/aqrr
      - runs/moving_random/ddqn
      - runs/moving_random/ms_ddqn
      - runs/moving_random/ecms_ddqn
      - runs/moving_random/avg_only
      - runs/moving_random/redist_only
      - runs/moving_random/prio_only
      - runs/moving_random/aqrr
      - runs/fixed/ddqn.ipynb
      - runs/fixed/ms_ddqn.ipynb
      - runs/fixed/ecms_ddqn.ipynb
      - runs/fixed/avg_only.ipynb
      - runs/fixed/redist_only.ipynb
      - runs/fixed/prio_only.ipynb
      - runs/fixed/aqrr.ipynb
      - runs/random/ddqn.ipynb
      - runs/random/ms_ddqn.ipynb
      - runs/random/ecms_ddqn.ipynb
      - runs/random/avg_only.ipynb
      - runs/random/redist_only.ipynb
      - runs/random/prio_only.ipynb
      - runs/random/aqrr.ipynb
      - runs/moving_fixed/ddqn.ipynb
      - runs/moving_fixed/ms_ddqn.ipynb
      - runs/moving_fixed/ecms_ddqn.ipynb
      - runs/moving_fixed/avg_only.ipynb
      - runs/moving_fixed/redist_only.ipynb
      - runs/moving_fixed/prio_only.ipynb
      - runs/moving_fixed/aqrr.ipynb
      - runs/moving_random/ddqn.ipynb
      - runs/moving_random/ms_ddqn.ipynb
      - runs/moving_random/ecms_ddqn.ipynb
      - runs/moving_random/avg_only.ipynb
      - runs/moving_random/redist_only.ipynb
      - runs/moving_random/prio_only.ipynb
      - runs/moving_random/aqrr.ipynb
      # The first section quotes the tuning study's finding in one line.
      - reports/tuning/headline.md
    params:
      - report
      - verdicts
      - moving
    # reports/ item by item: the sensitivity stage writes reports/sensitivity.md and reports/sensitivity/.
    outs:
      - runs/report.ipynb
      - reports/README.md:
          cache: false
      - reports/tables:
          cache: false
      - reports/figures:
          cache: false
      - reports/notebooks:
          cache: false
      - reports/recordings:
          cache: false

  # The sensitivity study (`make sensitivity`): per question, a spec stage writes the SPEC of its sweep from
  # the declarations in aqrr/study/sensitivity/questions.py and params.yaml, and a sweep stage runs it with
  # `aqrr sweep`; then the report. The spec stage depends on all of aqrr/ and takes seconds; a SPEC that comes
  # out the same leaves its sweep as it is. A sweep's directory persists between runs (DVC does not delete it
  # first), so a rerun keeps every cell whose config hash is unchanged and trains only what changed. `aqrr
  # sweep` starts a local Ray: run these stages inside a loopback-only network namespace on a machine where Ray
  # must not bind to the network (the Makefile does).
  spec:
    matrix:
      name: ${sensitivity.sweeps}
    cmd: >-
      mkdir -p runs/sensitivity &&
      python -m aqrr.study.sensitivity.questions ${item.name} --out runs/sensitivity/${item.name}.yaml
    deps:
      - aqrr
    params:
      - sensitivity.seeds
      - sensitivity.episodes
      - sensitivity.blocked_seeds
      - config
      - eval
    outs:
      - runs/sensitivity/${item.name}.yaml

  sweep:
    matrix:
      name: ${sensitivity.sweeps}
    cmd: aqrr sweep runs/sensitivity/${item.name}.yaml --out runs/sensitivity/${item.name}
    # The SPEC and the folders a cell runs; not aqrr/commands (the CLI's parsing changes no cell's result).
    deps:
      - aqrr/__init__.py
      - aqrr/errors.py
      - aqrr/world
      - aqrr/learning
      - aqrr/evaluation
      - aqrr/sweep
      - runs/sensitivity/${item.name}.yaml
    outs:
      - runs/sensitivity/${item.name}:
          persist: true

  sensitivity:
    cmd: >-
      mkdir -p runs reports &&
      jupytext --to ipynb --output - notebooks/sensitivity.py
      | papermill --no-progress-bar - runs/sensitivity.ipynb
      -p runs runs/sensitivity -p out reports
      -p last_episodes ${report.last_episodes} -p n_resamples ${report.n_resamples}
      -p bootstrap_seed ${report.bootstrap_seed} -p params_file params.yaml
    deps:
      - aqrr
      - notebooks/sensitivity.py
      - runs/sensitivity/reference
      - runs/sensitivity/horizon
      - runs/sensitivity/consistency
      - runs/sensitivity/leave_one_out
      - runs/sensitivity/averaging
      - runs/sensitivity/selection
      - runs/sensitivity/blocked
      - runs/sensitivity/budget
      - runs/sensitivity/shaping
    params:
      - report
      - verdicts
    outs:
      - runs/sensitivity.ipynb
      - reports/sensitivity.md:
          cache: false
      - reports/sensitivity:
          cache: false

  # The tuning study (`make tuning`, docs/tuning.md): the SPEC of its tuning sweep from params.yaml's
  # `tuning`, the sweep (every method at every grid cell on the tuning seeds), the choice (written to
  # reports/tuning/chosen.yaml, committed), the judging sweep's SPEC from it and the sweep (the chosen and
  # protocol settings on the test seeds, and the budget arm), then the report. Spec stages and sweeps as the
  # sensitivity study's: a SPEC that comes out the same leaves its sweep as it is; a sweep keeps every cell
  # whose config hash is unchanged, so a changed grid trains only its new cells.
  tuning_spec:
    cmd: >-
      mkdir -p runs/tuning &&
      python -m aqrr.study.tuning.protocol tuning --out runs/tuning/tuning.yaml
    deps:
      - aqrr
    params:
      - tuning
      - config
      - eval
      - study.seeds
    outs:
      - runs/tuning/tuning.yaml

  tuning_sweep:
    cmd: aqrr sweep runs/tuning/tuning.yaml --out runs/tuning/tuning
    deps:
      - aqrr/__init__.py
      - aqrr/errors.py
      - aqrr/world
      - aqrr/learning
      - aqrr/evaluation
      - aqrr/sweep
      - runs/tuning/tuning.yaml
    outs:
      - runs/tuning/tuning:
          persist: true

  tuning_choice:
    cmd: >-
      python -m aqrr.study.tuning.protocol choose --runs runs/tuning/tuning --out reports/tuning/chosen.yaml
    deps:
      - aqrr
      - runs/tuning/tuning
    params:
      - tuning
      - report.last_episodes
    outs:
      - reports/tuning/chosen.yaml:
          cache: false

  judging_spec:
    cmd: >-
      python -m aqrr.study.tuning.protocol judging --chosen reports/tuning/chosen.yaml
      --out runs/tuning/judging.yaml
    deps:
      - aqrr
      - reports/tuning/chosen.yaml
    params:
      - tuning
      - config
      - eval
      - study.seeds
    outs:
      - runs/tuning/judging.yaml

  judging_sweep:
    cmd: aqrr sweep runs/tuning/judging.yaml --out runs/tuning/judging
    deps:
      - aqrr/__init__.py
      - aqrr/errors.py
      - aqrr/world
      - aqrr/learning
      - aqrr/evaluation
      - aqrr/sweep
      - runs/tuning/judging.yaml
    outs:
      - runs/tuning/judging:
          persist: true

  tuning:
    cmd: >-
      mkdir -p runs reports &&
      jupytext --to ipynb --output - notebooks/tuning.py
      | papermill --no-progress-bar - runs/tuning.ipynb
      -p runs runs/tuning -p chosen reports/tuning/chosen.yaml -p out reports
      -p last_episodes ${report.last_episodes} -p n_resamples ${report.n_resamples}
      -p bootstrap_seed ${report.bootstrap_seed} -p params_file params.yaml
    deps:
      - aqrr
      - notebooks/tuning.py
      - reports/tuning/chosen.yaml
      - runs/tuning/tuning
      - runs/tuning/judging
    params:
      - report
      - verdicts
      - tuning
    outs:
      - runs/tuning.ipynb
      - reports/tuning.md:
          cache: false
      - reports/tuning/tables:
          cache: false
      - reports/tuning/figures:
          cache: false
      - reports/tuning/headline.md:
          cache: false
