# Training and evaluation: the same two rules for Lego and for captures. A scene is any
# folder data/<scene>/ holding a Lego-style dataset (transforms_{train,test}.json).


rule train:
    input:
        "data/{scene}/transforms_train.json",
    output:
        model="results/train/{scene}/model.pt",
        log="results/train/{scene}/train_log.csv",
    params:
        settings=lambda w: settings_json(w.scene, TRAIN_KEYS),
    log:
        "results/logs/{scene}/train.log",
    benchmark:
        "results/benchmarks/{scene}/train.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=60,
    shell:
        "python -m pipeline train --data data/{wildcards.scene} --out results/train/{wildcards.scene}"
        " --config-json {params.settings:q} 2>&1 | tee {log:q}"


rule evaluate:
    input:
        model="results/train/{scene}/model.pt",
        train_log="results/train/{scene}/train_log.csv",
        test="data/{scene}/transforms_test.json",
    output:
        directory("results/{scene}"),
    params:
        settings=lambda w: settings_json(w.scene, EVALUATE_KEYS),
    log:
        "results/logs/{scene}/evaluate.log",
    benchmark:
        "results/benchmarks/{scene}/evaluate.tsv"
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    shell:
        "python -m pipeline evaluate --model {input.model:q} --data data/{wildcards.scene}"
        " --out {output:q} --train-log {input.train_log:q} --config-json {params.settings:q}"
        " 2>&1 | tee {log:q}"
