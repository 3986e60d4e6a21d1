# Mid fusion over a lift as a sequence: each sample's unimodal probabilities (the nets mid
# fusion stacks) through mid fusion's net give that sample's evidence, accumulated over the
# lift so far with a GRU's correction, as strategy=temporal does with its sensor fusion net.
# Trained on whole lifts (batch_size lifts per step, interleaved by class) of the stacking
# features (conf/stacking/, as mid fusion); needs a split that keeps lifts whole.
defaults:
  - /optimizer@optimizer: adam   # conf/optimizer/
  - _self_

_target_: fillsense.strategies.kinds.TemporalMidFusion
name: temporal_mid
modalities: ${data.modalities}   # every sense of the data; modalities=[..] picks a subset
net:
  _target_: fillsense.nets.build_temporal_stacking
  frame: [100, 100, 100, 100]   # mid fusion's net, on each sample's unimodal probabilities
  hidden: 16                    # the GRU over the evidence; 0: the accumulated evidence alone
  layers: 1
epochs: 20
batch_size: 7               # whole lifts per optimizer step, interleaved by class (7: one of each)
sense_dropout: 0.0          # per training lift, each sense dropped with this probability (>= 1 kept)
sense_dropout_mode: replace   # the lift seen dropped; paired: whole and dropped in the same step
lift_sense_dropout: true    # false: only the frame epochs drop senses
# > 0: first that many epochs of the frame encoder alone, on shuffled samples of frame_batch_size;
# not here: after mid fusion's 10 such epochs, lift epochs took 1-4 points per lift (2026-12-21)
frame_epochs: 0
frame_batch_size: 5
