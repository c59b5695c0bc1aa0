# A SLURM cluster, through snakemake-executor-plugin-slurm (pip install snakemake-executor-plugin-slurm):
#   snakemake --profile workflow/profiles/slurm results/<scene>
# Each job is submitted with sbatch, sized by its rule's threads and resources (mem_mb ->
# --mem, runtime -> --time in minutes, threads -> --cpus-per-task); the GPU requests below
# (resource `gpu` -> --gpus) go to the stages that use one. Site specifics (account,
# partitions) belong in default-resources / set-resources here or on the command line, e.g.
#   --default-resources slurm_account=<account> slurm_partition=<cpu partition>
#   --set-resources train:slurm_partition=<gpu partition>
executor: slurm
jobs: 20                  # jobs queued at once
latency-wait: 60          # shared file systems show new files late
printshellcmds: true
rerun-incomplete: true
show-failed-logs: true
retries: 1                # one resubmission, e.g. after a node failure or preemption
default-resources:
  runtime: 30             # minutes, for rules that declare none
  mem_mb: 2000
set-resources:
  train:
    gpu: 1
  evaluate:
    gpu: 1
  render_video:
    gpu: 1
  ablation_train:
    gpu: 1
  ablation_evaluate:
    gpu: 1
  fit_image:
    gpu: 1
