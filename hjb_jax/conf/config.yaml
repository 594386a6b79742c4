# hjb-train: one element primitive. Every key is typed by hjb_jax.config.schema.TrainConfig.
defaults:
  - train_schema
  - element: rectangle
  - trainer: default
  - model: gp
  - cost: default
  - optional trainer_model: ${trainer}  # trainer=ppo / sb3_ppo imply model.type=ppo
  - override hydra/launcher: joblib   # --multirun jobs run in parallel on the local cores
  - _self_

discount: 0.1
u_max: 1.0
seed: 0
out_dir: outputs/train/${element.kind}-${model.type}-s${seed}
progress: true
figures: true
reference: auto

hydra:
  run:
    dir: ${out_dir}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-${element.kind}-${model.type}
  # joblib: n_jobs=-1 uses every core. On a cluster, install hydra-submitit-launcher and pass
  # hydra/launcher=submitit_slurm (or submitit_local, or ray with hydra-ray-launcher).
  launcher:
    n_jobs: -1
  job:
    chdir: false
