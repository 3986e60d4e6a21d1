# python -m fillsense.train strategy=<name> [seed=N] [modalities=[vision,tactile]] [experiment=..]
defaults:
  - _self_
  - data: simulated
  - unimodal: selected        # model selection + calibration; unimodal=paper: the paper's fixed epochs
  - strategy: tactile
  - stacking: cross_fit       # mid fusion's training inputs (conf/stacking/); stacking=in_sample: the paper's
  - trainer: cpu
  - logger: tensorboard
  - callbacks: default
  - reference: default       # the reference learners beside every run; reference=none: none
  - experiment: null
  # hydra/launcher: basic (Hydra's default), joblib (local jobs), submitit_slurm (a cluster)

experiment_name: default
seed: 0
modalities: null            # null: the strategy's own (a fusion: every sense of the data); a subset
store_dir: outputs/store    # trained unimodal nets, shared by strategies and sweep jobs
reuse_only: false           # true: a strategy fails instead of training a missing unimodal net
channels_last: true         # the CNNs' images and conv weights in NHWC layout: faster on a GPU
                            #   (trainer=gpu, docs/gpu.md) and on a CPU (a sensor-fusion job
                            #   of the demo 1.5x faster: max-pooling is slow in NCHW); the same
                            #   nets up to rounding
# torch's CPU threads per job. auto: this machine's cores (its CPU affinity) shared among the
# jobs the launcher runs at once (hydra.launcher.n_jobs): more threads than free cores make a
# small net's every op wait on a descheduled thread (two 2-thread jobs on 2 cores: 10x slower)
threads: auto
# multirun: each job runs in a child process, so a killed job fails alone and the sweep goes
# on. Not where Lightning starts the DDP ranks itself (it re-runs the launcher's command line).
isolate_jobs: true
# The strategies the experiments sweep (Hydra's comma lists), in the report's order: the
# paper's seven (experiment=paper, leakfree, demo) and the fusions that experiment=ablation
# crosses with subsets of senses. A new strategy (conf/strategy/<name>.yaml) joins a sweep here.
strategies:
  paper: tactile,proprio,vision,hard_vote,soft_vote,mid_fusion,sensor_fusion
  fusions: hard_vote,soft_vote,product_vote,mid_fusion,sensor_fusion

hydra:
  callbacks:
    # a multirun with a failed, killed or missing job exits 1 with one summary, after all ran
    sweep_outcome:
      _target_: fillsense.rundir.sweep_outcome.SweepOutcome
  run:
    dir: outputs/runs/${strategy.name}/seed=${seed}/${now:%Y-%m-%d_%H-%M-%S-%f}
  sweep:
    dir: outputs/sweeps/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S-%f}
    # the job's overrides (less the inert keys), hashed past 200 bytes (formats/run_files.py)
    subdir: ${fillsense.job_dirname:${hydra.job.override_dirname}}
  job:
    chdir: false
    config:
      override_dirname:
        # the overrides left out of a job's directory name (they change no result):
        # fillsense/formats/inert_keys.py's DIRNAME_EXCLUDES, the one list of what changes none
        exclude_keys: ${fillsense.dirname_excludes:}
