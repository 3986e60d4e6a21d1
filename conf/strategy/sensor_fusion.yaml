# One net over the raw senses: a conv arm (4 blocks, dense) for each image sense, a dense arm
# (4 x 100) over the vector senses, joined in 100 units, three more dense layers, the output layer.
defaults:
  - /optimizer@optimizer: adam   # conf/optimizer/
  - _self_

_target_: fillsense.strategies.kinds.SensorFusion
name: sensor_fusion
modalities: ${data.modalities}   # every sense of the data; modalities=[..] picks a subset
net:
  _target_: fillsense.nets.build_sensor_fusion
  conv_blocks: 4
  channels: 16
  conv_dense: 100
  arm: [100, 100, 100, 100]
  dense_arms: joint       # the paper's one arm over the vector senses; per_sense: one each
  join: 100
  head: [100, 100, 100]
# The paper gives none. 10, its CNN's, stop the conv arm while it is still learning on the
# default simulated data (lifts held out, seeds 0-2: 60.4 % at 10 epochs, 71.6 at 20;
# docs/measurements/2026-12-21.md), as the sense-dropout recipes found with an arm per sense.
epochs: 20
batch_size: 32
batches_per_read: 1       # batches per loader read, stepped one by one (conf/unimodal/paper.yaml)
sense_dropout: 0.0          # per training sample, each sense dropped with this probability (>= 1 kept)
sense_dropout_mode: replace   # the sample seen dropped; paired: whole and dropped in the same step
sense_loss: 0.0             # > 0: a head on each sense's arm, its loss weighted so (needs per_sense arms)
