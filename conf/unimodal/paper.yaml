# The unimodal nets every strategy of a seed shares (trained once, kept in the model store).
vision:
  net: {_target_: fillsense.nets.build_cnn, blocks: 8, channels: 16, dense: 64}
  optimizer: {_target_: torch.optim.Adam, _partial_: true, lr: 0.001}
  epochs: 10
  batch_size: 32
tactile:
  net: {_target_: fillsense.nets.build_mlp, hidden: [100, 100, 100, 100]}
  optimizer: {_target_: torch.optim.Adam, _partial_: true, lr: 0.001}
  epochs: 10
  batch_size: 32
proprio:
  net: {_target_: fillsense.nets.build_mlp, hidden: [100, 100, 100, 100]}
  optimizer: {_target_: torch.optim.Adam, _partial_: true, lr: 0.001}
  epochs: 50       # the paper: proprioception needs far more epochs to converge
  batch_size: 32
