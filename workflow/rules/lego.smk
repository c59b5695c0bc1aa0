# The NeRF-synthetic Lego scene, from the folder, archive or URL named by `lego_source`.


rule prepare_lego:
    output:
        train="data/lego/transforms_train.json",
        val="data/lego/transforms_val.json",
        test="data/lego/transforms_test.json",
    params:
        source=config["lego_source"],
        # the digest flag only when one is configured (a folder source has no digest)
        sha256=["--sha256", config["lego_sha256"]] if config["lego_sha256"] else [],
        resolution=config["resolution"],
    log:
        "results/logs/lego/prepare_lego.log",
    benchmark:
        "results/benchmarks/lego/prepare_lego.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=30,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline prepare_lego --source {params.source:q} --out data/lego"
        " --resolution {params.resolution} {params.sha256:q} 2>&1 | tee {log:q}"
