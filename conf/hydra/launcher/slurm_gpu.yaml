# @package hydra.launcher
# tapkit's SLURM settings: one job per array task, one GPU each (pip install "tapkit[slurm]").
#   python -m tapkit -m +method=surgmotion trainer=gpu hydra/launcher=slurm_gpu \
#       hydra.launcher.partition=gpu data=surgicalmotion data.root=DIR data.sequence=all
# Every key of hydra-submitit-launcher's submitit_slurm can be overridden (docs/config.md).
defaults:
  - submitit_slurm

partition: null          # the SLURM partition (null: the cluster's default)
gpus_per_task: 1         # one GPU per tapkit job (add trainer=gpu to the command)
cpus_per_task: 8         # data loading, OpenCV flow and matching
mem_gb: 32
timeout_min: 240         # time limit per job (minutes); rerun the sweep to resume a killed job
array_parallelism: 32    # jobs of the array running at once
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
