# The NeRF-synthetic Lego scene, from the folder, archive or URL named by `lego_source`
# (top level, or under `scenes: {lego: ...}` like every other setting of the scene).


rule prepare_lego:
    output:
        train="data/lego/transforms_train.json",
        val="data/lego/transforms_val.json",
        test="data/lego/transforms_test.json",
        # every prepared file's SHA-256: what train and evaluate depend on besides the JSONs
        checksums="data/lego/checksums.sha256",
    params:
        source=lego_settings()["lego_source"],
        # the digest flag only when one is configured (a folder source has no digest)
        sha256=["--sha256", lego_settings()["lego_sha256"]] if lego_settings()["lego_sha256"] else [],
        resolution=lego_settings()["resolution"],
        # A local source's files (paths, sizes, modification times), so that a file changed or
        # added inside the folder reruns this rule: a folder as input would only be seen through
        # its own mtime, which a file changed in a subfolder (train/r_0.png) leaves alone.
        source_state=lambda w: source_fingerprint(lego_settings()["lego_source"]),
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
