# Run sweeps on a SLURM cluster through Hydra's submitit launcher:
#   pip install hydra-submitit-launcher
#   torchmsk convert -m hydra/launcher=slurm effect=injury,slope,spring hydra.launcher.partition=cpu
# Each job is one conversion; they need no GPU and about 2 CPU cores and 4 GB each.
defaults:
  - submitit_slurm

timeout_min: 120
cpus_per_task: 2
mem_gb: 4
tasks_per_node: 1
nodes: 1
partition: null
array_parallelism: 64
