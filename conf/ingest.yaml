# python -m fillsense.ingest [data=<config>] [data.dataset_dir=...]: build the sample cache
defaults:
  - data: simulated
  - _self_

hydra:
  run:
    dir: outputs/ingest/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
