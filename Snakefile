# Phone video -> camera poses -> radiance field -> novel views.
#   snakemake -c2                 the synthetic demo video, end to end (results/demo)
#   snakemake -c2 results/<scene> for data/<scene>/video.mp4 (or photos/), or results/lego
# Rules live in workflow/rules/, every tunable in workflow/config.yaml, checked against
# workflow/schemas/config.schema.yaml before any job runs. Each rule runs one
# `python -m pipeline <stage>` command; the logic lives in the `pipeline` package.
import os

from snakemake.utils import min_version, validate

from pipeline.config import check_config_files, coerce_strings

min_version("9.0")

# `snakemake --report report.zip`: the scenes' own report pages, training logs and experiment plots.
report: "workflow/report/workflow.rst"

configfile: os.path.join(workflow.basedir, "workflow", "config.yaml")
check_config_files(workflow.configfiles)  # a key given twice in a file is an error, not lost
coerce_strings(config)  # --config "train={iterations: 300}" passes nested values as strings
validate(config, os.path.join(workflow.basedir, "workflow", "schemas", "config.schema.yaml"))

# Scene names are plain words; the folder names results/ uses for itself are not scenes.
wildcard_constraints:
    scene=r"(?!(?:train|eval|video|export|logs|benchmarks|ablation|image2d|runs)$)[A-Za-z0-9_-]+",
    name=r"(?!runs$)[A-Za-z0-9_-]+",
    variant=r"[A-Za-z0-9_-]+",

include: "workflow/rules/common.smk"
include: "workflow/rules/lego.smk"
include: "workflow/rules/capture.smk"
include: "workflow/rules/nerf.smk"
include: "workflow/rules/experiments.smk"


# The embedded default: the synthetic demo video, through every stage.
rule all:
    default_target: True
    input:
        "results/demo",
