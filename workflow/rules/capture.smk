# Captures: data/<scene>/video.{mp4,mov,m4v} (any case) or data/<scene>/photos/
#   -> extract_frames -> sfm (COLMAP) -> to_transforms -> data/<scene>/transforms_{train,val,test}.json,
# the Lego-style dataset that train/evaluate read. `snakemake data/<scene>/transforms_train.json`
# stops there. Each rule passes only its own config section, so a settings change reruns just
# the stages it concerns. Helpers in common.smk (capture_source, section_json).

# Lego's transforms come from its own rule, not from COLMAP.
ruleorder: prepare_lego > to_transforms


rule demo_video:
    # The synthetic demo capture (no wildcard): made when data/demo/video.mp4 is absent
    # (or when the `demo` settings change), so `snakemake results/demo` runs the whole video path.
    output:
        video="data/demo/video.mp4",
        truth="data/demo/ground_truth.json",
    params:
        cfg=json.dumps({"demo": scene_config(config, "demo")["demo"]}, sort_keys=True),
    log:
        "results/logs/demo/demo_video.log",
    benchmark:
        "results/benchmarks/demo/demo_video.tsv"
    threads: 2
    resources:
        mem_mb=1000,
        runtime=15,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline demo_video --out {output.video:q} --truth {output.truth:q} --threads {threads}"
        " --config-json {params.cfg:q} 2>&1 | tee {log:q}"


rule extract_frames:
    input:
        source=capture_source,
    output:
        images=directory("data/{scene}/images"),
        report="data/{scene}/frames.json",
    params:
        cfg=lambda w: section_json(w, "frames"),
    log:
        "results/logs/{scene}/extract_frames.log",
    benchmark:
        "results/benchmarks/{scene}/extract_frames.tsv"
    threads: 2
    resources:
        mem_mb=1500,
        runtime=30,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline extract_frames --source {input.source:q} --out {output.images:q}"
        " --report {output.report:q} --config-json {params.cfg:q} 2>&1 | tee {log:q}"


rule sfm:
    input:
        images="data/{scene}/images",
        report="data/{scene}/frames.json",
    output:
        colmap=directory("data/{scene}/colmap"),
        undistorted=directory("data/{scene}/images_undistorted"),
    params:
        cfg=lambda w: section_json(w, "sfm", "sfm"),
        runtime=lambda w, threads: runtime_args(w.scene, "sfm"),  # no rerun trigger (common.smk)
    log:
        "results/logs/{scene}/sfm.log",
    benchmark:
        "results/benchmarks/{scene}/sfm.tsv"
    # sfm.threads (1: repeatable poses); -1: every core, which --cores caps (--set-threads sfm=N
    # overrides). COLMAP gets exactly what the job is given, and sfm.json says if it repeats.
    threads: lambda w: scene_settings(w)["sfm"]["threads"] if scene_settings(w)["sfm"]["threads"] > 0 else (os.cpu_count() or 1)
    resources:
        mem_mb=4000,
        runtime=60,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline sfm --images {input.images:q} --frames-json {input.report:q}"
        " --out {output.colmap:q} --undistorted {output.undistorted:q} --threads {threads}"
        " --config-json {params.cfg:q} {params.runtime:q} 2>&1 | tee {log:q}"


rule to_transforms:
    input:
        colmap="data/{scene}/colmap",
        undistorted="data/{scene}/images_undistorted",
    output:
        train="data/{scene}/transforms_train.json",
        val="data/{scene}/transforms_val.json",
        test="data/{scene}/transforms_test.json",
        nerfstudio="data/{scene}/transforms.json",  # the same dataset for ns-train (nerfstudio's layout)
        points="data/{scene}/sparse_pc.ply",
    params:
        cfg=lambda w: section_json(w, "transforms"),
    log:
        "results/logs/{scene}/to_transforms.log",
    benchmark:
        "results/benchmarks/{scene}/to_transforms.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/pipeline.yaml"
    shell:
        "python -m pipeline to_transforms --colmap {input.colmap:q} --undistorted {input.undistorted:q}"
        " --out data/{wildcards.scene} --config-json {params.cfg:q} 2>&1 | tee {log:q}"
