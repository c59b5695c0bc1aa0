# Helpers shared by the rules. No pipeline logic here: only what each rule passes on.
import json
import os
from pathlib import Path

from snakemake_interface_executor_plugins.settings import DeploymentMethod

from pipeline.config import scene_config
from pipeline.video import find_capture

# With --use-conda each rule runs in workflow/envs/pipeline.yaml, which holds this package's
# dependencies but not the package itself: `python -m pipeline` then finds it here.
if DeploymentMethod.CONDA in workflow.deployment_settings.deployment_method:
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [workflow.basedir, os.environ.get("PYTHONPATH")]))

# Settings that decide what a trained model is (train's params), and what evaluation reads.
TRAIN_KEYS = ["seed", "device", "model", "downscale", "background", "near", "far", "train"]
EVALUATE_KEYS = ["device", "downscale", "background", "near", "far", "evaluate"]


def scene_settings(wildcards):
    """The merged settings of one scene: top level with `scenes[scene]` over it."""
    return scene_config(config, wildcards.scene)


def settings_json(scene, keys):
    """JSON of just the settings a stage reads, so Snakemake's params trigger is precise."""
    settings = scene_config(config, scene)
    keys = list(keys)
    if "model" in keys:
        keys.append(settings["model"])  # the chosen model's own section, e.g. `nerf`
    return json.dumps({key: settings[key] for key in keys}, sort_keys=True)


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
    """evaluate's --frames-json/--sfm-json/--points-ply for the inputs above, if any."""
    if not input.get("colmap"):
        return []
    return ["--frames-json", input.frames, "--sfm-json", f"{input.colmap}/sfm.json",
            "--points-ply", f"{input.colmap}/points3D.ply"]
