# python -m fillsense.ingest [data=<config>] [data.dataset_dir=...]: build the sample cache
defaults:
  - data: simulated
  - _self_

hydra:
  run:
    dir: outputs/ingest/${now:%Y-%m-%d_%H-%M-%S}
  job:
    name: ingest           # its log: <run dir>/ingest.log (each recording's line is there)
    chdir: false
