# Written by the tuning_choice stage (python -m aqrr.study.tuning.protocol choose): per scenario
# and method, the grid cell with the highest mean average_return over the tuning seeds
# 1000..1019 (score). The judging sweep retrains them on the test seeds. Do not edit: rerun the stage.
fixed:
  ddqn:
    gamma: 0.9
    lr: 0.001
    score: 15.931230914400988
  ms_ddqn:
    gamma: 0.95
    lr: 0.001
    score: 17.432372549815504
  ecms_ddqn:
    gamma: 0.95
    lr: 0.001
    score: 17.188524045328663
  redist_only:
    gamma: 0.84
    lr: 0.001
    score: 17.22000038582308
  aqrr:
    gamma: 0.84
    lr: 0.001
    score: 16.687092654415473
random:
  ddqn:
    gamma: 0.95
    lr: 0.0003
    score: 13.588367918221985
  ms_ddqn:
    gamma: 0.95
    lr: 0.0003
    score: 13.954490743281923
  ecms_ddqn:
    gamma: 0.9
    lr: 0.0003
    score: 13.480001249648694
  redist_only:
    gamma: 0.84
    lr: 0.0003
    score: 14.084496672824702
  aqrr:
    gamma: 0.6
    lr: 0.003
    score: 13.75864636883762
