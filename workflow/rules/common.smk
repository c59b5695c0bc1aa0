# Helpers shared by the rules. No pipeline logic here: only what each rule passes on.
import json

from pipeline.config import scene_config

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
