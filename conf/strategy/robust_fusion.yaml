# Sensor fusion for a robot whose sensors may fail: an arm per vector sense, trained with
# sense dropout (each training sample also seen with each sense dropped with p 0.3, paired
# with its whole copy) and a head on each sense's arm (sense_loss). On make demo's data, lifts
# held out, 10 paired seeds: within 2 points of the best other way with any one sense
# missing, within 1.3 of the same net without dropout with every sense (docs/predict.md,
# "When a sensor fails"; docs/measurements/2026-12-21.md). Not the paper's net: its own name.
defaults:
  - sensor_fusion
  - _self_

name: robust_fusion
net:
  dense_arms: per_sense
sense_dropout: 0.3
sense_dropout_mode: paired
sense_loss: 0.1
