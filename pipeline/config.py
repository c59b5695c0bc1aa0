"""The workflow configuration: one file, one schema, for Snakemake and for the CLI.

``workflow/config.yaml`` holds every default; ``workflow/schemas/config.schema.yaml`` is applied
by Snakemake's ``validate()`` and by :func:`validate` here, so a bad key fails the same way
either way, naming the key.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import jsonschema
import yaml

from pipeline import PipelineError

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = ROOT / "workflow" / "config.yaml"
SCHEMA = ROOT / "workflow" / "schemas" / "config.schema.yaml"


def deep_merge(base: dict, override: dict) -> dict:
    """``base`` updated with ``override``, recursing into nested dicts (inputs untouched)."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def validate(config: dict, source: str = "config") -> None:
    """Raise PipelineError naming the offending key when ``config`` breaks the schema."""
    schema = yaml.safe_load(SCHEMA.read_text())
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(config), key=lambda e: list(e.absolute_path))
    if errors:
        lines = []
        for err in errors:
            key = ".".join(str(p) for p in err.absolute_path) or "(top level)"
            lines.append(f"  {key}: {err.message}")
        raise PipelineError(
            "config",
            f"{source} is invalid:\n"
            + "\n".join(lines)
            + f"\nSee {DEFAULT_CONFIG.relative_to(ROOT)} for every key and its meaning.",
        )


def parse_scalar(raw: str):
    """A command-line value as YAML would read it, plus what YAML 1.1 leaves as text: ``1e-3``."""
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        return raw
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def _resolve_ref(node: dict, schema: dict) -> dict:
    while isinstance(node, dict) and "$ref" in node:
        target = schema
        for part in node["$ref"].lstrip("#/").split("/"):
            target = target[part]
        node = {**target, **{k: v for k, v in node.items() if k != "$ref"}}
    return node


def _allowed_types(node: dict) -> set[str]:
    types = node.get("type")
    found = set([types] if isinstance(types, str) else types or [])
    for key in ("oneOf", "anyOf"):
        for option in node.get(key, []):
            found |= _allowed_types(option)
    return found


def coerce_strings(config: dict, schema: dict | None = None) -> dict:
    """Parse, in place, string values where the schema wants a number, boolean or null.

    ``snakemake --config "train={iterations: 300}"`` hands nested values over as strings
    (Snakemake reads them with YAML's BaseLoader); this makes them what the schema expects.
    """
    schema = schema or yaml.safe_load(SCHEMA.read_text())

    def walk(value, node):
        node = _resolve_ref(node, schema)
        if isinstance(value, dict):
            props = node.get("properties", {})
            extra = node.get("additionalProperties")
            for key in list(value):
                sub = props.get(key, extra if isinstance(extra, dict) else None)
                if sub is not None:
                    value[key] = walk(value[key], sub)
            return value
        if isinstance(value, str):
            allowed = _allowed_types(node)
            if allowed and "string" not in allowed:
                return parse_scalar(value)
        return value

    return walk(config, schema)


class _StrictLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a key given twice in one mapping: plain YAML keeps the last
    and silently drops the first (a second ``train:`` block would discard the first one)."""


def _mapping_without_duplicates(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None,
                None,
                f"key {key!r} appears twice (first on line {seen[key] + 1}); YAML would keep "
                "only the last, silently dropping the first: merge the two",
                key_node.start_mark,
            )
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping_without_duplicates)


def load_yaml(path: str | Path) -> Any:
    """The YAML document in ``path`` (None if empty); a duplicate key or bad syntax is a
    :class:`PipelineError` naming the file and line."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as fh:  # a stream, so that YAML's marks name the file
            return yaml.load(fh, Loader=_StrictLoader)
    except OSError as exc:
        raise PipelineError("config", f"cannot read config file {path}: {exc}") from exc
    except yaml.YAMLError as exc:
        raise PipelineError("config", f"{path}: {exc}") from None


def check_config_files(paths) -> None:
    """Fail early on a config file that Snakemake's own (lenient) YAML loading would accept with
    a key silently lost; called from the Snakefile for every --configfile."""
    for path in paths:
        load_yaml(path)


def load_defaults() -> dict:
    return load_yaml(DEFAULT_CONFIG)


def parse_override(item: str) -> dict:
    """``"train.iterations=100"`` -> ``{"train": {"iterations": 100}}`` (value parsed as YAML)."""
    if "=" not in item:
        raise PipelineError("config", f"--set expects KEY=VALUE, got {item!r}")
    key, raw = item.split("=", 1)
    value: Any = parse_scalar(raw) if raw else None
    for part in reversed(key.split(".")):
        value = {part: value}
    return value


def scene_config(config: dict, scene: str) -> dict:
    """The settings for one scene: the top level with ``scenes[scene]`` merged over it."""
    merged = deep_merge({k: v for k, v in config.items() if k != "scenes"}, config.get("scenes", {}).get(scene, {}))
    return merged


def resolve(
    config_file: str | None = None,
    config_json: str | None = None,
    overrides: list[str] | None = None,
    scene: str | None = None,
) -> dict:
    """Defaults <- config file <- JSON (what a Snakemake rule passes) <- --set overrides.

    Returns the validated settings for ``scene`` (scene overrides applied, ``scenes`` removed).
    """
    config = load_defaults()
    if config_file:
        config = deep_merge(config, load_yaml(config_file) or {})
    if config_json:
        try:
            config = deep_merge(config, json.loads(config_json))
        except json.JSONDecodeError as exc:
            raise PipelineError("config", f"--config-json is not valid JSON: {exc}") from exc
    for item in overrides or []:
        config = deep_merge(config, parse_override(item))
    validate(config)
    return scene_config(config, scene) if scene else scene_config(config, "")


# The settings each stage's result depends on (with `model`, also the chosen model's own
# section): the Snakefile passes each rule these, and run.json records them.
STAGE_KEYS = {
    "train": ("seed", "device", "model", "downscale", "background", "near", "far", "train"),
    "evaluate": ("device", "downscale", "background", "near", "far", "evaluate"),
    "render_video": ("device", "downscale", "background", "near", "far", "evaluate"),  # the evaluate.video_* keys
    "export": ("device", "downscale", "background", "near", "far", "evaluate", "export"),
}
# Keys of a model's config section that the trainer reads, not the model's constructor.
TRAINER_KEYS = ("iterations",)


def model_settings(settings: dict) -> dict:
    """The chosen model's own section (``settings[settings["model"]]``), constructor arguments only."""
    return {k: v for k, v in settings[settings["model"]].items() if k not in TRAINER_KEYS}


def training_steps(settings: dict) -> int:
    """How many steps training runs: ``train.iterations``, or when that is null the chosen model's
    own ``iterations`` (each model has a step count suited to it in workflow/config.yaml).

    >>> training_steps({"model": "tensorf", "train": {"iterations": None}, "tensorf": {"iterations": 40}})
    40
    >>> training_steps({"model": "tensorf", "train": {"iterations": 7}, "tensorf": {"iterations": 40}})
    7
    """
    steps = settings["train"]["iterations"]
    return int(settings[settings["model"]]["iterations"] if steps is None else steps)


def variant_settings(settings: dict, variant: str) -> dict:
    """Settings of one NeRF ablation variant: the scene's settings, the ablation's shared budget
    (steps, an optional time cap, resolution, views) and then the variant's own overrides."""
    ablation = settings["ablation"]
    if variant not in ablation["variants"]:
        raise PipelineError(
            "config", f"no ablation variant {variant!r} (ablation.variants has {', '.join(ablation['variants'])})"
        )
    shared = {
        "downscale": ablation["downscale"],
        "train": {"iterations": ablation["iterations"], "time_budget_s": ablation["time_budget_s"]},
        "evaluate": {"every": ablation["evaluate_every"], "video_frames": 0},
    }
    return deep_merge(deep_merge(settings, shared), ablation["variants"][variant])
