# The study protocol. `dvc repro` reads it; `dvc params diff` shows what changed since the last commit.
# Which switches each variant turns on (K, n-step, redistribution, selection) lives in the variant registry,
# aqrr/learning/variants.py; the scenarios' maps and held-out map seeds in aqrr/world/scenarios.py.

study:
  # The registries' lists (a test holds them equal): the train stages of dvc.yaml are their product.
  scenarios: [fixed, random, moving_fixed, moving_random]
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

# How both reports turn a test into a verdict (aqrr/study/verdicts.py). Declared before the run that the
# reports show; a claim of equality is judged by a TOST at these margins, never by a CI that contains 0.
verdicts:
  alpha: 0.05          # family-wise level of the Holm correction, and each TOST's level
  min_tail: 100        # resamples a p at its Holm threshold rests on, at least
  resamples: 200000    # paired bootstrap resamples of every test in a declared family: >= 2 * min_tail * m / alpha
  # Equivalence margins, in each measure's unit, with why they are that size. A difference inside a margin
  # is one the study treats as no difference in practice.
  margins:
    average_reward_per_step: 0.01   # about a tenth of DDQN's reward per step on the fixed map (0.1) and under a
                                    # sixth of redistribution's gain over it: smaller changes move no ranking in Tables 2/3
    reward_per_step_pooled: 0.01    # the same size for the ratio of sums (the two share a scale)
    average_return: 1.0             # a tenth of DDQN's return on the fixed map; one goal reward (+10) in ten episodes
    success: 0.05                   # five points of success rate: one success more in every other training's last ten
    success_steps: 2.0              # two steps, 2-3% of a successful episode's 60-90 steps
    average_steps: 2.0              # the same two steps for Formula 14's steps over all last episodes
    episodes_to_streak: 5.0         # five episodes, 5% of a training's 100
    return_std: 0.5                 # half a unit of return's spread over the last ten episodes
    success_return_std: 0.5         # the same for successful episodes only
    greedy_success: 0.05            # five points of greedy success rate
    greedy_optimality: 0.03         # 3% longer than the shortest path
    greedy_time_ratio: 0.03         # the same 3% against the time-aware path of a moving map
    pct: 5.0                        # a % lead over DDQN, in points: half the paper's claimed AQRR gain (8.33-11.43%)
    pp: 5.0                         # a change of a % lead, in percentage points: the same half

# Moving obstacles (the report's section 7; aqrr/study/reproduction/moving.py): does AQRR-DDQN's lead over DDQN
# hold when obstacles move? AQRR-DDQN minus DDQN, paired by seed, on every moving scenario of study.scenarios.
# The declared family, Holm-corrected over these measures x those scenarios: the paper's headline measure, the
# return every variant earns alike, and the held-out maps' success. The other measures are exploratory.
moving:
  family: [average_reward_per_step, average_return, greedy_success]

# The sensitivity study (aqrr/study/sensitivity/questions.py, reports/sensitivity.md): every cell trains seeds 0..seeds-1
# for `episodes` episodes (the budget question 3x as many), over `config` above, evaluated greedily on
# eval.maps held-out maps; the blocked-scenario question trains blocked_seeds, a full study cell's.
sensitivity:
  # The sweeps, one DVC stage each (a test holds them equal to aqrr.study.sensitivity.questions.sweeps()).
  sweeps: [reference, horizon, consistency, leave_one_out, averaging, selection, blocked, budget, shaping]
  seeds: 30
  episodes: 100
  blocked_seeds: 100

# The tuning study (aqrr/study/tuning/protocol.py): every method tuned on the same grid on tuning seeds, then
# its chosen setting and its protocol setting retrained on fresh test seeds. Declared before anything runs.
tuning:
  methods: [ddqn, ms_ddqn, ecms_ddqn, redist_only, aqrr]
  scenarios: [fixed, random]
  grid:                      # the same for every method; the protocol's (gamma, lr) = (0.6, 0.001) is a cell
    gamma: [0.6, 0.75, 0.84, 0.9, 0.95]
    lr: [0.0003, 0.001, 0.003]
  tuning_seeds: {first: 1000, count: 20}   # disjoint from the main study's 0..99 and from the test seeds
  test_seeds: {first: 2000, count: 100}
  episodes: 100
  # Mean return over the last report.last_episodes episodes of each training: the one objective every method
  # shares. Reward per step rewards short episodes (an early collision ends one), and redistribution changes
  # what a method's target optimises but not the return an episode earns.
  criterion: average_return
  budget: {methods: [ddqn, aqrr], multiple: 3, seeds: 30}  # chosen settings, 3x the episodes, test seeds 2000..2029
  # The measures of the declared family, which Holm corrects over on every scenario: each tuned method against
  # tuned DDQN, tuned AQRR-DDQN against tuned redistribution only, and the budget arm's AQRR-DDQN against
  # DDQN. The criterion, the paper's own headline measure and the held-out maps' success. Every other
  # interval (the other measures, each method against its protocol, selection optimism) is exploratory.
  family: [average_return, average_reward_per_step, greedy_success]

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
  tuning:
    grid: {gamma: [0.6, 0.9], lr: [0.001]}
    tuning_seeds: {first: 1000, count: 2}
    test_seeds: {first: 2000, count: 3}
    episodes: 3
    budget: {seeds: 2}
