# A slice of the tuning study (15 settings of one method on one scenario, its 20 tuning seeds, 100 episodes,
# 100 held-out evaluation maps): grouped against --no-group, and as one 300-row population for its peak RSS
# (docs/speed.md, "The grouping benchmark").
grid:
  - name: "aqrr-gamma{gamma}-lr{lr}"
    axes: {variant: [aqrr], gamma: [0.6, 0.75, 0.84, 0.9, 0.95], lr: [0.0003, 0.001, 0.003]}
    scenario: random
    seeds: [1000, 1001, 1002, 1003, 1004, 1005, 1006, 1007, 1008, 1009, 1010, 1011, 1012, 1013, 1014, 1015, 1016, 1017, 1018, 1019]
    episodes: 100
