# The seed's experiments: 2D image fits and the NeRF ablation, each a target with a table.
#   snakemake -c2 results/image2d/astronaut      (or any data/image2d/<name>.png|jpg)
#   snakemake -c2 results/ablation/lego
# Helpers in common.smk (image2d_*, ablation_*).


rule fit_image:
    input:
        image2d_files,
    output:
        "results/image2d/runs/{name}/{variant}/metrics.json",
        "results/image2d/runs/{name}/{variant}/reconstruction.png",
        "results/image2d/runs/{name}/{variant}/log.csv",
    params:
        source=image2d_source,
        settings=lambda w: image2d_json(w.variant),
        runtime=lambda w, threads: operational_args(config, "fit_image"),  # no rerun trigger (common.smk)
    log:
        "results/logs/image2d/{name}/{variant}.log",
    benchmark:
        "results/benchmarks/image2d/{name}/{variant}.tsv"
    # One thread each, so `-c2` fits two variants at once: a 1024×256 MLP step keeps two
    # threads only ~55-75 % busy (bench/bench_image2d.py --threads 1 vs 2, 2026-12-20: 7.5-8.1
    # vs 5.9-8.7 ms a baseline step, 22.2-23.2 vs 14.4-14.6 a SIREN step); two fits side by
    # side do ~1.4-1.9x the steps a second of one fit on two threads.
    threads: 1
    priority: image2d_priority
    resources:
        mem_mb=2000,
        runtime=30,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline fit_image --image {params.source:q} --variant {wildcards.variant:q}"
        " --out results/image2d/runs/{wildcards.name}/{wildcards.variant} --threads {threads}"
        " --config-json {params.settings:q} {params.runtime:q} 2>&1 | tee {log:q}"


rule image2d_report:
    input:
        lambda w: expand("results/image2d/runs/{name}/{variant}/metrics.json", name=w.name,
                         variant=config["image2d"]["variants"]),
    output:
        report(directory("results/image2d/{name}"), patterns=["{plot}.png"], caption="../report/experiments.rst",
               category="Experiments", subcategory="2D image fits", labels={"image": "{name}", "plot": "{plot}"}),
    params:
        runs=lambda w, input: [a for m in input for a in ("--run", str(Path(m).parent))],
    log:
        "results/logs/image2d/{name}/report.log",
    benchmark:
        "results/benchmarks/image2d/{name}/report.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline report --kind image2d --out {output:q} {params.runs:q} 2>&1 | tee {log:q}"


rule ablation_train:
    input:
        unpack(lambda w: dataset_inputs(w, "train")),
    output:
        model="results/ablation/runs/{scene}/{variant}/model.pt",
        log="results/ablation/runs/{scene}/{variant}/train_log.csv",
    params:
        settings=lambda w: ablation_json(w, TRAIN_KEYS, "train"),
        runtime=lambda w, threads: operational_args(ablation_settings(w), "train"),  # no rerun trigger
    log:
        "results/logs/ablation/{scene}/{variant}/train.log",
    benchmark:
        "results/benchmarks/ablation/{scene}/{variant}/train.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=60,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline train --data data/{wildcards.scene}"
        " --out results/ablation/runs/{wildcards.scene}/{wildcards.variant}"
        " --threads {threads} --config-json {params.settings:q} {params.runtime:q} 2>&1 | tee {log:q}"


rule ablation_evaluate:
    input:
        unpack(lambda w: dataset_inputs(w, "test")),
        model="results/ablation/runs/{scene}/{variant}/model.pt",
    output:
        directory("results/ablation/runs/{scene}/{variant}/eval"),
    params:
        settings=lambda w: ablation_json(w, EVALUATE_KEYS, "evaluate"),
        runtime=lambda w, threads: operational_args(ablation_settings(w), "evaluate"),  # no rerun trigger
    log:
        "results/logs/ablation/{scene}/{variant}/evaluate.log",
    benchmark:
        "results/benchmarks/ablation/{scene}/{variant}/evaluate.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline evaluate --model {input.model:q} --data data/{wildcards.scene}"
        " --out {output:q} --threads {threads} --config-json {params.settings:q} {params.runtime:q}"
        " 2>&1 | tee {log:q}"


rule ablation_report:
    input:
        lambda w: expand("results/ablation/runs/{scene}/{variant}/eval", scene=w.scene,
                         variant=scene_config(config, w.scene)["ablation"]["variants"]),
    output:
        report(directory("results/ablation/{scene}"), patterns=["{plot}.png"], caption="../report/experiments.rst",
               category="Experiments", subcategory="NeRF ablation", labels={"scene": "{scene}", "plot": "{plot}"}),
    params:
        runs=lambda w, input: [a for e in input for a in
                               ("--run", f"{Path(e).parent.name}={Path(e).parent},{e}")],
    log:
        "results/logs/ablation/{scene}/report.log",
    benchmark:
        "results/benchmarks/ablation/{scene}/report.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline report --kind ablation --out {output:q} {params.runs:q} 2>&1 | tee {log:q}"
