# A lift as a sequence: each sample's senses through the sensor fusion net's arms and join
# (its class log-probabilities, accumulated over the lift so far, are the evidence), a GRU
# over the evidence in time order adding what unfolds over the lift. The frame encoder is
# first trained as sensor fusion's net is (frame_epochs on shuffled samples), then the whole
# net on whole lifts (epochs, batch_size lifts per step); needs a split that keeps lifts
# whole. On make demo's data, lifts held out, this recipe was chosen on seeds 0-9 (docs/results.md,
# "One verdict per lift"; docs/measurements/2026-12-21.md).
defaults:
  - /optimizer@optimizer: adam   # conf/optimizer/
  - _self_

_target_: fillsense.strategies.kinds.Temporal
name: temporal
modalities: ${data.modalities}   # every sense of the data; modalities=[..] picks a subset
net:
  _target_: fillsense.nets.build_temporal_fusion
  conv_blocks: 4
  channels: 16
  conv_dense: 100
  arm: [100, 100, 100, 100]
  dense_arms: per_sense     # the frame encoder's vector arms: one per sense, or joint (the paper's one)
  join: 100
  head: [100, 100, 100]
  hidden: 16                # the GRU over the evidence; 0: the accumulated evidence alone
  layers: 1
epochs: 10                  # on whole lifts, after the frame epochs
batch_size: 7               # whole lifts per optimizer step, interleaved by class (7: one of each)
sense_dropout: 0.0          # per training lift, each sense dropped with this probability (>= 1 kept)
sense_dropout_mode: replace   # the lift seen dropped; paired: whole and dropped in the same step
lift_sense_dropout: true    # false: only the frame epochs drop senses
sense_loss: 0.0             # > 0: a head on each sense's arm of the frame encoder, its loss weighted so
frame_epochs: 20            # first, the frame encoder alone, on shuffled samples (sensor fusion's 20 epochs)
frame_batch_size: 32        # samples per step in those epochs (sensor fusion's batches)
