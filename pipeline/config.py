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
            "config", f"{source} is invalid:\n" + "\n".join(lines)
            + f"\nSee {DEFAULT_CONFIG.relative_to(ROOT)} for every key and its meaning."
        )


def load_defaults() -> dict:
    return yaml.safe_load(DEFAULT_CONFIG.read_text())


def parse_override(item: str) -> dict:
    """``"train.iterations=100"`` -> ``{"train": {"iterations": 100}}`` (value parsed as YAML)."""
    if "=" not in item:
        raise PipelineError("config", f"--set expects KEY=VALUE, got {item!r}")
    key, raw = item.split("=", 1)
    value: Any = yaml.safe_load(raw) if raw else None
    for part in reversed(key.split(".")):
        value = {part: value}
    return value


def scene_config(config: dict, scene: str) -> dict:
    """The settings for one scene: the top level with ``scenes[scene]`` merged over it."""
    merged = deep_merge({k: v for k, v in config.items() if k != "scenes"},
                       config.get("scenes", {}).get(scene, {}))
    return merged


def resolve(config_file: str | None = None, config_json: str | None = None,
            overrides: list[str] | None = None, scene: str | None = None) -> dict:
    """Defaults <- config file <- JSON (what a Snakemake rule passes) <- --set overrides.

    Returns the validated settings for ``scene`` (scene overrides applied, ``scenes`` removed).
    """
    config = load_defaults()
    if config_file:
        path = Path(config_file)
        try:
            config = deep_merge(config, yaml.safe_load(path.read_text()) or {})
        except (OSError, yaml.YAMLError) as exc:
            raise PipelineError("config", f"cannot read config file {path}: {exc}") from exc
    if config_json:
        try:
            config = deep_merge(config, json.loads(config_json))
        except json.JSONDecodeError as exc:
            raise PipelineError("config", f"--config-json is not valid JSON: {exc}") from exc
    for item in overrides or []:
        config = deep_merge(config, parse_override(item))
    validate(config)
    return scene_config(config, scene) if scene else scene_config(config, "")
