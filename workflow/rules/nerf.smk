# Training, evaluation, the video and the scene's folder: the same rules for Lego and for captures. A scene is any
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
        unpack(lambda w: dataset_inputs(w, "test")),
        model="results/train/{scene}/model.pt",
    output:
        directory("results/eval/{scene}"),
    params:
        settings=lambda w: settings_json(w.scene, EVALUATE_KEYS, "evaluate"),
        runtime=lambda w, threads: runtime_args(w.scene, "evaluate"),  # no rerun trigger (common.smk)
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
        "python -m pipeline evaluate --model {input.model:q} --data data/{wildcards.scene} --out {output:q}"
        " --threads {threads} --config-json {params.settings:q} {params.runtime:q} 2>&1 | tee {log:q}"


rule render_video:
    # Its own rule (nerfstudio's ns-render beside ns-eval): a new camera path or frame count
    # renders the video again without scoring the test views again (common.smk, UNREAD).
    input:
        unpack(lambda w: dataset_inputs(w, "test")),
        model="results/train/{scene}/model.pt",
    output:
        directory("results/video/{scene}"),
    params:
        settings=lambda w: settings_json(w.scene, RENDER_VIDEO_KEYS, "render_video"),
        runtime=lambda w, threads: runtime_args(w.scene, "render_video"),  # no rerun trigger (common.smk)
    log:
        "results/logs/{scene}/render_video.log",
    benchmark:
        "results/benchmarks/{scene}/render_video.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline render_video --model {input.model:q} --data data/{wildcards.scene} --out {output:q}"
        " --threads {threads} --config-json {params.settings:q} {params.runtime:q} 2>&1 | tee {log:q}"


rule scene_report:
    input:
        unpack(capture_report_inputs),
        unpack(lambda w: dataset_inputs(w, "test")),
        scores="results/eval/{scene}",
        video="results/video/{scene}",
        train_log="results/train/{scene}/train_log.csv",
        benchmarks=stage_benchmarks,
    output:
        # `snakemake --report report.zip` shows the scene's own report.html (with all it links).
        report(directory("results/{scene}"), htmlindex="report.html", caption="../report/scene.rst",
               category="Scenes", labels={"scene": "{scene}"}),
    params:
        capture=lambda w, input: capture_report_args(input),
        benchmarks=lambda w, input: [a for f in input.benchmarks for a in ("--benchmark", f)],
    log:
        "results/logs/{scene}/scene_report.log",
    benchmark:
        "results/benchmarks/{scene}/scene_report.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline scene_report --eval {input.scores:q} --video {input.video:q} --out {output:q}"
        " --train-log {input.train_log:q} --data data/{wildcards.scene}"
        " {params.capture:q} {params.benchmarks:q} 2>&1 | tee {log:q}"


rule export:
    # results/export/<scene>, not inside results/<scene>: that folder is scene_report's one output.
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
