# The study protocol. `dvc repro` reads it; `dvc params diff` shows what changed since the last commit.
# Which switches each variant turns on (K, n-step, redistribution, selection) lives in the variant registry,
# aqrr/learning/variants.py; the scenarios' maps and held-out map seeds in aqrr/world/scenarios.py.

study:
  # The registries' lists (a test holds them equal): the train stages of dvc.yaml are their product.
  scenarios: [fixed, random]
  variants: [ddqn, ms_ddqn, ecms_ddqn, avg_only, redist_only, prio_only, aqrr]
  seeds: 100          # trainings per (scenario, variant): seeds 0..99 (paper §4.2: 100 trainings)
  episodes: 100       # episodes per training (Table 1: maximum number of iterations)
  device: cpu
  threads: 1         # torch CPU threads, shared out among the workers (each gets at least 1)
  workers: 2         # processes the seeds are split over, one per core; results do not depend on it

# Paper Table 1, applied to every variant (they override the preset; the presets share these defaults).
config:
  eps_start: 0.99         # initial exploration factor
  eps_end: 0.01           # minimum exploration factor
  gamma: 0.6              # reward attenuation factor
  lr: 0.001               # learning rate
  target_sync: 100        # update step interval C
  expand_c: 1.5           # expansion factor c (used when selection is reward-prioritized)
  top_h: 0.5              # selection probability h (idem)
  max_episode_steps: 1000 # maximum number of steps per episode
  buffer_size: 20000      # replay buffer size
  learning_starts: 500    # minimum exploration number
  batch_size: 128
  eps_decay_episodes: 90  # not in the paper: epsilon reaches its floor at episode 90 (our choice)
  # Average estimation coefficient K = 5 is set by the presets that average (avg_only, aqrr).

# Greedy evaluation of a scenario that draws maps: its held-out map seeds base + i, i < maps, with the base
# in the scenario registry (random: 2**31; training maps are drawn in [0, 2**31), so these are disjoint from
# every training map), the same for every variant.
eval:
  maps: 100

# Training trajectories written to the rerun recordings.
trace:
  seeds: 3        # seeds 0..2
  episodes: 4     # evenly spaced from the first episode to the last

report:
  last_episodes: 10     # paper §4.2: return and reward per step over the last 10 episodes of each training
  n_resamples: 5000     # bootstrap resamples per interval
  bootstrap_seed: 0
  random_maps_shown: 6  # the paper's Fig. 10 shows six random maps

# The sensitivity study (aqrr/study/sensitivity/questions.py, reports/sensitivity.md): every cell trains seeds 0..seeds-1
# for `episodes` episodes (the budget question 3x as many), over `config` above, evaluated greedily on
# eval.maps held-out maps; the blocked-scenario question trains blocked_seeds, a full study cell's.
sensitivity:
  # The sweeps, one DVC stage each (a test holds them equal to aqrr.study.sensitivity.questions.sweeps()).
  sweeps: [reference, horizon, consistency, leave_one_out, averaging, selection, blocked, budget, shaping]
  seeds: 30
  episodes: 100
  blocked_seeds: 100

# `python -m aqrr.commands.smoke` (make smoke) merges this over the values above in a temporary copy of the repo
# and runs the same pipeline there. Nothing else reads it. Semantics stay those of the study (1000 steps
# per episode): only the sizes shrink. One worker: starting a worker server costs a stage ~15 s on a slow
# host (20 of its 43 s), about a fifth of CI's time over 14 stages; tests/test_notebooks.py runs the train
# notebook with two workers instead.
smoke:
  study: {seeds: 2, episodes: 3, workers: 1}
  eval: {maps: 3}
  trace: {seeds: 1, episodes: 2}
  report: {n_resamples: 200, random_maps_shown: 3}
  sensitivity: {seeds: 2, episodes: 3, blocked_seeds: 2}
