# Everyday local runs:  snakemake --workflow-profile workflow/profiles/default results/<scene>
# (Snakemake looks for profiles/default/ beside the Snakefile only, so name this one.)
cores: 2                  # this project's machines have 2 cores; raise it on yours
printshellcmds: true      # show each stage's `python -m pipeline ...` command
rerun-incomplete: true    # a job killed mid-way reruns instead of stopping the workflow
show-failed-logs: true    # print the log of a failed stage
keep-going: false         # stop at the first failure (the stages depend on each other)
latency-wait: 5
