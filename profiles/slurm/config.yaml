# Snakemake workflow profile for a SLURM cluster (snakemake-executor-plugin-slurm 2.8;
# install it with `pip install -c requirements.lock -e ".[slurm]"`). docs/CLUSTER.md explains it.
#
#   snakemake --workflow-profile profiles/slurm --config profile=paper
#
# Edit the lines marked EDIT for your cluster; everything else can stay. Each rule's threads,
# mem_mb, runtime (minutes) and gpu come from sdmb/pipeline/resources.py (measured step times), so
# only override them below if your nodes are much slower or faster.
executor: slurm
jobs: 200                    # Slurm jobs queued or running at once
keep-going: true             # an offline download fails alone; every other task still runs
rerun-incomplete: true
latency-wait: 60             # shared filesystems show outputs late
retries: 1                   # one retry (e.g. a node failure), with the same resources
printshellcmds: true
slurm-init-seconds-before-status-checks: 40
default-resources:
  slurm_account: "EDIT-your-account"      # EDIT: `sacctmgr show assoc user=$USER format=account`
  slurm_partition: "EDIT-cpu-partition"   # EDIT: `sinfo -s`; CPU jobs (datasets, BC, evaluation, tables)
  mem_mb: 2048                            # fallback for a rule without its own
  runtime: 60
set-resources:
  train:
    # EDIT: the partition with GPUs. Jobs with gpu=1 (DT, PSSA, SDMB at paper sizes) ask
    # `--gpus=1`; add gpu_model: "a100" for a given card, or use slurm_extra: "'--gres=gpu:1'"
    # where the cluster expects GRES syntax.
    slurm_partition: "EDIT-gpu-partition"
  # dataset:
  #   slurm_extra: "'--constraint=internet'"   # if only some nodes can reach Hugging Face
