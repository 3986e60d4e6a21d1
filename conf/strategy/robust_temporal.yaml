# The temporal strategy for a robot whose sensors may fail: its frame encoder trained as
# robust_fusion's net is (an arm per sense, sense dropout 0.3 paired, sense heads weighted
# 0.1) in the frame epochs, then the lift epochs on whole senses (lift_sense_dropout: false;
# with dropout there too it lost 10 points per lift). On make demo's data, lifts held out, 20
# paired seeds: 80.7 % of the lifts with every sense (6.1 under strategy=temporal, level
# with robust_fusion), and per sample 72.7 / 88.1 / 51.9 % with the camera / joints /
# fingertips missing, where strategy=temporal falls to 59.1 / 58.7 / 41.5 (docs/results.md,
# "One verdict per lift"; docs/measurements/2026-12-21.md). Not the default: its own name.
defaults:
  - temporal
  - _self_

name: robust_temporal
sense_dropout: 0.3
sense_dropout_mode: paired
sense_loss: 0.1
lift_sense_dropout: false
