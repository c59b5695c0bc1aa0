# Training and evaluation: the same two rules for Lego and for captures. A scene is any
# folder data/<scene>/ holding a Lego-style dataset (transforms_{train,test}.json) or one
# nerfstudio / instant-ngp transforms.json (see scene_kind in common.smk).


rule train:
    input:
        unpack(lambda w: dataset_inputs(w, "train")),
    output:
        model="results/train/{scene}/model.pt",
        log=report("results/train/{scene}/train_log.csv", caption="../report/train_log.rst",
                   category="Training", labels={"scene": "{scene}", "file": "train_log.csv"}),
    params:
        settings=lambda w: settings_json(w.scene, TRAIN_KEYS, "train"),
        runtime=lambda w, threads: runtime_args(w.scene, "train"),  # no rerun trigger (common.smk)
    log:
        "results/logs/{scene}/train.log",
    benchmark:
        "results/benchmarks/{scene}/train.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=60,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline train --data data/{wildcards.scene} --out results/train/{wildcards.scene}"
        " --threads {threads} --config-json {params.settings:q} {params.runtime:q} 2>&1 | tee {log:q}"


rule evaluate:
    input:
        unpack(capture_report_inputs),
        unpack(lambda w: dataset_inputs(w, "test")),
        model="results/train/{scene}/model.pt",
        train_log="results/train/{scene}/train_log.csv",
        benchmarks=stage_benchmarks,
    output:
        # `snakemake --report report.zip` shows the scene's own report.html (with all it links).
        report(directory("results/{scene}"), htmlindex="report.html", caption="../report/evaluate.rst",
               category="Scenes", labels={"scene": "{scene}"}),
    params:
        settings=lambda w: settings_json(w.scene, EVALUATE_KEYS, "evaluate"),
        runtime=lambda w, threads: runtime_args(w.scene, "evaluate"),  # no rerun trigger (common.smk)
        capture=lambda w, input: capture_report_args(input),
        benchmarks=lambda w, input: [a for f in input.benchmarks for a in ("--benchmark", f)],
    log:
        "results/logs/{scene}/evaluate.log",
    benchmark:
        "results/benchmarks/{scene}/evaluate.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline evaluate --model {input.model:q} --data data/{wildcards.scene}"
        " --out {output:q} --train-log {input.train_log:q} --threads {threads} --config-json {params.settings:q}"
        " {params.runtime:q} {params.capture:q} {params.benchmarks:q} 2>&1 | tee {log:q}"


rule export:
    # results/export/<scene>, not inside results/<scene>: that folder is evaluate's one output.
    input:
        unpack(lambda w: dataset_inputs(w, "train")),
        model="results/train/{scene}/model.pt",
    output:
        directory("results/export/{scene}"),
    params:
        settings=lambda w: settings_json(w.scene, EXPORT_KEYS, "export"),
        runtime=lambda w, threads: runtime_args(w.scene, "export"),  # no rerun trigger (common.smk)
    log:
        "results/logs/{scene}/export.log",
    benchmark:
        "results/benchmarks/{scene}/export.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline export --model {input.model:q} --data data/{wildcards.scene} --out {output:q}"
        " --threads {threads} --config-json {params.settings:q} {params.runtime:q} 2>&1 | tee {log:q}"
