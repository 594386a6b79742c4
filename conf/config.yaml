# hjb-train: one element primitive. Every key is typed by hjb_jax.config.TrainConfig.
defaults:
  - train_schema
  - element: rectangle
  - trainer: default
  - model: gp
  - cost: default
  - optional trainer_model: ${trainer}  # trainer=ppo / sb3_ppo imply model.type=ppo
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
    dir: multirun/train
    subdir: ${hydra.job.num}
  job:
    chdir: false
