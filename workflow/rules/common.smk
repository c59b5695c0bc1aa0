# Helpers shared by the rules. No pipeline logic here: only what each rule passes on.
import copy
import json
import os
from pathlib import Path

from snakemake_interface_executor_plugins.settings import DeploymentMethod

from pipeline.config import STAGE_KEYS, parse_scalar, scene_config, variant_settings
from pipeline.lego import source_fingerprint
from pipeline.video import find_capture

# With --use-conda each rule runs in workflow/envs/pipeline.yaml, which holds this package's
# dependencies but not the package itself: `python -m pipeline` then finds it here.
if DeploymentMethod.CONDA in workflow.deployment_settings.deployment_method:
    # (Set, not read: update() rather than os.environ[...], which `snakemake --lint` takes for a
    # variable the user must provide.)
    os.environ.update(PYTHONPATH=os.pathsep.join(filter(None, [workflow.basedir, os.environ.get("PYTHONPATH")])))

# The settings each stage reads, passed to it in two parts:
#   params.settings  JSON of the settings that decide the stage's result: a change reruns the stage
#                    (Snakemake's params trigger) and everything downstream;
#   params.runtime   `--set KEY=VALUE` flags for the OPERATIONAL settings below, which change how a
#                    stage runs or how often it logs, never its result (to float rounding): a change
#                    reruns nothing. Its function names `threads`, and Snakemake leaves params that
#                    are computed from threads, resources, input or output ("derived" params) out of
#                    the params trigger (snakemake/persistence: non_derived_params), while the shell
#                    command's text, the code trigger, is the same whatever the values.
# A time cap is operational too: a capped run is not reproducible anyway, so after changing
# one, `--forcerun train` retrains. tests/test_workflow.py checks this with real dry runs.
TRAIN_KEYS, EVALUATE_KEYS, RENDER_VIDEO_KEYS, EXPORT_KEYS = (
    list(STAGE_KEYS[stage]) for stage in ("train", "evaluate", "render_video", "export"))
OPERATIONAL = {
    # device: CPU and CUDA agree to rounding; log_every/checkpoint_every: rows of train_log.csv
    # and resumable checkpoints (train.fingerprint ignores them too).
    "train": ["device", "train.log_every", "train.checkpoint_every", "train.time_budget_s"],
    # chunk: rays per forward pass; every ray is rendered on its own, so only rounding changes.
    "evaluate": ["device", "evaluate.chunk"],
    "render_video": ["device", "evaluate.chunk"],
    "export": ["device", "evaluate.chunk"],
    "fit_image": ["device", "image2d.log_every"],
    "sfm": ["sfm.verbose"],  # COLMAP's own log lines
}
# Keys of a section a stage shares with another but does not read: left out of its params, so
# that changing them reruns only the stage that reads them (a new video path: not the scores).
UNREAD = {
    "evaluate": ["evaluate.video_frames", "evaluate.video_fps", "evaluate.video_scale",
                 "evaluate.video_elevation_deg", "evaluate.path"],
    "render_video": ["evaluate.every", "evaluate.ssim"],
}


def lego_settings():
    """The settings of scene `lego`, whose source keys prepare_lego reads (scenes.lego over the top level)."""
    return scene_config(config, "lego")


def scene_settings(wildcards):
    """The merged settings of one scene: top level with `scenes[scene]` over it."""
    return scene_config(config, wildcards.scene)


def result_settings(settings, keys, stage):
    """The settings of `keys` (and the chosen model's own section, when `model` is one of them)
    without the stage's operational ones and those it does not read: what decides its result."""
    keys = list(keys) + ([settings["model"]] if "model" in keys else [])
    out = {key: copy.deepcopy(settings[key]) for key in keys}
    if "model" in keys and out.get("train", {}).get("iterations") is not None:
        out[settings["model"]].pop("iterations", None)  # the model's own step count, overridden
    for dotted in OPERATIONAL.get(stage, []) + UNREAD.get(stage, []):
        *parents, last = dotted.split(".")
        section = out
        for part in parents:
            section = section.get(part, {})
        section.pop(last, None)
    return out


def operational_args(settings, stage):
    """`--set KEY=VALUE` for the stage's operational settings."""
    args = []
    for dotted in OPERATIONAL.get(stage, []):
        value = settings
        for part in dotted.split("."):
            value = value[part]
        args += ["--set", f"{dotted}={cli_value(value)}"]
    return args


def cli_value(value):
    """`value` as `--set` reads it back (YAML): a plain word as it is, anything else as JSON."""
    return value if isinstance(value, str) and parse_scalar(value) == value else json.dumps(value)


def settings_json(scene, keys, stage):
    """JSON of the result-deciding settings a stage reads, so Snakemake's params trigger is precise."""
    return json.dumps(result_settings(scene_config(config, scene), keys, stage), sort_keys=True)


def runtime_args(scene, stage):
    """The operational flags of `stage` for `scene` (for a params function that names `threads`)."""
    return operational_args(scene_config(config, scene), stage)


def scene_kind(scene):
    """What data/<scene>/ is, from what the user put there. Input functions run when the DAG
    is built, before upstream rules have made anything, so this never looks at their outputs:
      lego             made by prepare_lego (its own source, not data/lego/)
      capture          a video or photos/ (or the generated demo): extract_frames -> sfm -> to_transforms
      transforms_json  one transforms.json and no split files (nerfstudio's ns-process-data,
                       instant-ngp's colmap2nerf.py): a ready dataset, trained on directly
      dataset          Lego-style transforms_{train,val,test}.json put there by hand
    """
    if scene == "lego":
        return "lego"
    root = Path("data") / scene
    if scene == "demo" or find_capture(root).exists():
        return "capture"
    if (root / "transforms.json").exists() and not (root / "transforms_train.json").exists():
        return "transforms_json"
    return "dataset"


def dataset_file(wildcards, split):
    """The JSON a stage reads for `split`: transforms_<split>.json, or the one transforms.json."""
    if scene_kind(wildcards.scene) == "transforms_json":
        return f"data/{wildcards.scene}/transforms.json"
    return f"data/{wildcards.scene}/transforms_{split}.json"


def capture_report_inputs(wildcards):
    """The capture stages' reports that results/<scene>/report.html shows (none for Lego or a
    ready-made dataset)."""
    if scene_kind(wildcards.scene) != "capture":
        return {}
    return {"frames": f"data/{wildcards.scene}/frames.json", "colmap": f"data/{wildcards.scene}/colmap"}


def capture_report_args(input):
    """scene_report's --frames-json/--sfm-json/--points-ply for the inputs above, if any."""
    if not input.get("colmap"):
        return []
    return ["--frames-json", input.frames, "--sfm-json", f"{input.colmap}/sfm.json",
            "--points-ply", f"{input.colmap}/points3D.ply"]


def dataset_inputs(wildcards, split):
    """What train (split `train`) or evaluate (`test`) reads of data/<scene>/: the split's JSON,
    and for Lego prepare_lego's checksums of every file, so that changed images rerun them too
    (Snakemake compares small inputs by checksum: a JSON rewritten unchanged reruns nothing)."""
    inputs = {"transforms": dataset_file(wildcards, split)}
    if scene_kind(wildcards.scene) == "lego":
        inputs["checksums"] = "data/lego/checksums.sha256"
    return inputs


def upstream_stages(scene):
    """(stage, a file it writes) for each stage before scene_report: the scene's data, model,
    scores and video."""
    kind = scene_kind(scene)
    stages = [("demo_video", "data/demo/video.mp4")] if scene == "demo" else []
    if kind == "lego":
        stages.append(("prepare_lego", "data/lego/transforms_train.json"))
    elif kind == "capture":
        stages += [("extract_frames", f"data/{scene}/frames.json"), ("sfm", f"data/{scene}/colmap"),
                   ("to_transforms", f"data/{scene}/transforms_train.json")]
    return stages + [("train", f"results/train/{scene}/model.pt"), ("evaluate", f"results/eval/{scene}"),
                     ("render_video", f"results/video/{scene}")]


def stage_benchmarks(wildcards):
    """The benchmark files of those stages, as inputs of scene_report: its page then shows the
    figures of the runs that made this result (Snakemake writes a job's benchmark when the job
    ends, so scene_report runs after them). A file is declared when it exists or when
    its stage has still to run (its output is missing): one deleted on its own drops out of the
    report rather than rerunning its stage. ancient(): new timings alone rerun nothing (a stage
    rerun that left its outputs as they were, say after a touched Lego source, does not
    rebuild the page); new scores or a new video rebuild it anyway."""
    scene = wildcards.scene
    return [ancient(bench) for stage, output in upstream_stages(scene)
            if os.path.exists(bench := f"results/benchmarks/{scene}/{stage}.tsv") or not os.path.exists(output)]


# ----------------------------------------------------------------------------- capture.smk

def capture_source(wildcards):
    """The scene's video or photo folder (data/<scene>/video.mp4 when there is neither)."""
    return str(find_capture(f"data/{wildcards.scene}"))


def section_json(wildcards, section, stage=None):
    """JSON of one config section, without `stage`'s operational keys (common.smk)."""
    return json.dumps(result_settings(scene_settings(wildcards), [section], stage), sort_keys=True)


# ----------------------------------------------------------------------------- experiments.smk

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")


def image2d_files(wildcards):
    """A user's image data/image2d/<name>.*, or nothing for a scikit-image sample."""
    return [str(p) for p in (Path("data/image2d") / f"{wildcards.name}{s}" for s in IMAGE_SUFFIXES)
            if p.exists()][:1]


def image2d_source(wildcards):
    files = image2d_files(wildcards)
    return files[0] if files else f"skimage:{wildcards.name}"


def image2d_json(variant):
    """Only what this variant's fit reads, so editing one variant reruns only that one."""
    settings = result_settings(config, ["seed", "image2d"], "fit_image")
    settings["image2d"]["variants"] = {variant: settings["image2d"]["variants"][variant]}
    return json.dumps(settings, sort_keys=True)


def image2d_priority(wildcards):
    """The costliest fits first (pipeline.image2d.multiply_adds), so that with -c2 the last
    one does not run alone: 9 min 19 s for the five when SIREN happened to start last."""
    from pipeline.image2d import multiply_adds, variant_config

    return multiply_adds(variant_config(config["image2d"], wildcards.variant))


def ablation_settings(wildcards):
    return variant_settings(scene_config(config, wildcards.scene), wildcards.variant)


def ablation_json(wildcards, keys, stage):
    """What one variant's train or evaluate reads (its result-deciding part, as in nerf.smk)."""
    return json.dumps(result_settings(ablation_settings(wildcards), keys, stage), sort_keys=True)
