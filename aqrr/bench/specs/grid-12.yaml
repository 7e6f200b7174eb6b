# The grouping benchmark (docs/speed.md, "Settings as a batch axis"): 12 settings (4 gamma x 3 lr) of
# aqrr-ddqn x 20 seeds x 50 episodes on the fixed map, run by `aqrr sweep` grouped and with --no-group.
grid:
  - name: "aqrr-gamma{gamma}-lr{lr}"
    axes: {variant: [aqrr], gamma: [0.6, 0.75, 0.84, 0.9], lr: [0.0003, 0.001, 0.003]}
    scenario: fixed
    seeds: 20
    episodes: 50
