# SLURM: every job of a multirun (one participant, day=all) is one task of a SLURM job
# array, submitted and watched by hydra-submitit-launcher (docs/scale-out.md).
#
#   hilo-protocol --multirun hydra/launcher=slurm hydra.launcher.partition=short \
#       +participant=virtual 'participant.seed=range(1,201)' day=all
#
# Run it from a folder on the cluster's shared file system: the data (./data/, or
# data_dir / HILO_DATA_DIR) and the sweep folder (./multirun/<date>_<time>/, with
# submitit's pickles and logs in .submitit/) must be visible from every node. The command
# waits until every job has ended, then lists the failed ones. Adapt the values below to
# your cluster, on the command line (hydra.launcher.KEY=VALUE) or in a copy of this file
# in your own --config-dir (<dir>/hydra/launcher/<name>.yaml, then hydra/launcher=<name>).
# Every key of submitit_slurm can be set; see hydra-submitit-launcher's documentation.
defaults:
  - submitit_slurm
  - _self_

# The job name SLURM shows (squeue, sacct).
name: hilo-protocol
# Your cluster's partition (sbatch --partition) and account (--account); null: the
# cluster's default.
partition: null
account: null
qos: null
# Wall-clock limit of one job, minutes. A two-day paper study of one virtual participant
# takes about 5 s, so this is generous; raise it for realtime=true.
timeout_min: 30
# One participant is one single-threaded process.
cpus_per_task: 1
tasks_per_node: 1
nodes: 1
# Memory per job, GB (a job uses about 0.3 GB).
mem_gb: 1
# At most this many participants run at once (the array's %limit).
array_parallelism: 64
# A job that times out or is preempted is requeued up to this many times; it resumes
# from its journal (completed trials are never repeated).
max_num_timeout: 3
# Shell lines run before the job, e.g. loading Python and activating the environment
# hilo-protocol is installed in:  ["module load python/3.11", "source ~/hilo/bin/activate"]
setup: null
# Anything else for sbatch, e.g. {mail-user: me@lab.org, mail-type: FAIL}.
additional_parameters: {}
