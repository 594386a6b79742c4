# hjb-train: one element primitive. Every key is typed by hjb_jax.config.schema.TrainConfig.
defaults:
  - train_schema
  - element: rectangle
  - trainer: default   # the model's default trainer replaces it (model/*.yaml); a command-line trainer=... wins
  - model: bspline     # the sparse critic (hjb_jax.models.bspline); model=gp: the dense GP, model=mlp, model=ppo
  - optional hydra/trainer_model: ${trainer}   # trainer=ppo / sb3_ppo imply model.type=ppo (see there)
  - cost: default
  - robot: single_integrator   # robot=unicycle / double_integrator (after model: they pick model=bspline)
  - override hydra/launcher: joblib   # --multirun jobs run in parallel on the local cores
  - _self_

# Every key not set here keeps the default of hjb_jax.config.schema.TrainConfig (discount 0.1,
# u_max 1, seed 0, progress, figures, reference auto): defaults are written there only.
out_dir: outputs/train/${element.kind}-${model.type}${robot_tag:${robot.name}}-s${seed}

hydra:
  run:
    dir: ${out_dir}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-${element.kind}-${model.type}${robot_tag:${robot.name}}
  # The joblib launcher's default n_jobs=-1 uses every core (hydra.launcher.n_jobs=N to cap it).
  # Not set here: another launcher would refuse the key. On a cluster: pip install
  # 'hjb_jax[cluster]' and pass hydra/launcher=submitit_slurm hydra.launcher.partition=...
  job:
    chdir: false
