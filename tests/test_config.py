import subprocess
import sys

import pytest

from pipeline import PipelineError
from pipeline.config import load_defaults, resolve, validate


def test_defaults_are_valid_and_overrides_apply():
    validate(load_defaults())
    settings = resolve(overrides=["train.iterations=7", "scenes.lego.train.lr=0.01"], scene="lego")
    assert settings["train"]["iterations"] == 7 and settings["train"]["lr"] == 0.01
    assert "scenes" not in settings
    assert resolve(overrides=["scenes.lego.train.lr=0.01"], scene="other")["train"]["lr"] != 0.01


@pytest.mark.parametrize(
    "override, key",
    [
        ("no_such_key=1", "no_such_key"),
        ("train.iterations=ten", "train.iterations"),
        ("train.batch_rays=0", "train.batch_rays"),
        ("device=tpu", "device"),
        ("scenes.lego.train.bogus=1", "bogus"),
    ],
)
def test_bad_settings_fail_naming_the_key(override, key):
    with pytest.raises(PipelineError, match=key):
        resolve(overrides=[override])


def test_cli_lists_stages_and_rejects_bad_config(subprocess_env, tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "pipeline", "--help"], capture_output=True, text=True, env=subprocess_env
    )
    assert out.returncode == 0
    for stage in ("prepare_lego", "train", "evaluate", "extract_frames", "sfm", "to_transforms"):
        assert stage in out.stdout
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline",
            "train",
            "--data",
            str(tmp_path),
            "--out",
            str(tmp_path / "o"),
            "--set",
            "train.lr=-1",
        ],
        capture_output=True,
        text=True,
        env=subprocess_env,
    )
    assert bad.returncode == 1 and "train.lr" in bad.stderr and "Traceback" not in bad.stderr


def test_snakemake_style_string_values_are_coerced_by_the_schema():
    from pipeline.config import coerce_strings

    config = {
        "train": {"iterations": "301", "time_budget_s": "null"},
        "lego_source": "123",
        "evaluate": {"ssim": "false"},
        "scenes": {"lego": {"train": {"lr": "0.1"}}},
    }
    coerce_strings(config)
    assert config == {
        "train": {"iterations": 301, "time_budget_s": None},
        "lego_source": "123",
        "evaluate": {"ssim": False},
        "scenes": {"lego": {"train": {"lr": 0.1}}},
    }


def test_exponent_notation_is_a_number_on_the_command_line():
    assert resolve(overrides=["train.lr=1e-3"])["train"]["lr"] == 1e-3
    from pipeline.config import coerce_strings

    assert coerce_strings({"train": {"lr": "5e-4"}})["train"]["lr"] == 5e-4


def test_a_key_given_twice_in_a_config_file_is_refused_naming_it(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("seed: 1\nablation:\n  time_budget_s: 60\nseed: 2\n")
    with pytest.raises(PipelineError, match=r"mine\.yaml.*'seed' appears twice \(first on line 1\)"):
        resolve(config_file=str(path))
    path.write_text("seed: 1\ntrain:\n  iterations: 7\n")  # the same keys at different levels are fine
    assert resolve(config_file=str(path))["train"]["iterations"] == 7


def test_training_ends_at_the_models_own_step_count_unless_train_iterations_says_otherwise():
    from pipeline.config import training_steps

    defaults = resolve()
    assert defaults["train"]["iterations"] is None
    assert training_steps(defaults) == defaults[defaults["model"]]["iterations"] > 0
    nerf = resolve(overrides=["model=nerf", "nerf.iterations=123"])
    assert training_steps(nerf) == 123
    assert training_steps(resolve(overrides=["model=nerf", "train.iterations=9"])) == 9
    assert training_steps(resolve(overrides=["train.iterations=0"])) == 0


def test_no_default_depends_on_the_clock():
    """Reproducible by default: no scene of the default config stops training on a time budget."""
    config = load_defaults()
    for scene in [""] + list(config.get("scenes", {})):
        assert resolve(scene=scene or None)["train"]["time_budget_s"] is None, scene


@pytest.mark.parametrize(
    "override, key",
    [
        ("scenes.mug.lego_source=x", "lego_source"),  # only prepare_lego reads it, for scene lego
        ("scenes.demo.resolution=100", "resolution"),
        ("scenes.mug.image2d.size=64", "image2d"),  # 2D fits are no scene
        ("scenes.lego.demo.frames=10", "demo"),  # only demo_video reads it, for scene demo
        ("scenes.lego.sfm.seed=1", "sfm"),  # Lego has no capture stages
        ("scenes.mug.scenes.x.seed=1", "scenes"),
    ],
)
def test_a_scene_key_that_no_rule_reads_for_that_scene_is_refused_by_name(override, key):
    with pytest.raises(PipelineError, match=rf"scenes\.\w+: '{key}' should not be valid"):
        resolve(overrides=[override])


def test_the_lego_source_keys_apply_under_scenes_lego():
    settings = resolve(
        overrides=["scenes.lego.resolution=100", "scenes.lego.lego_source=/x", "scenes.demo.demo.frames=10"],
        scene="lego",
    )
    assert settings["resolution"] == 100 and settings["lego_source"] == "/x"


@pytest.mark.parametrize("name", ["nerf", "tensorf"])
def test_each_model_default_lives_in_the_config_only(name):
    # A constructor default would be a second source that can drift from workflow/config.yaml
    # (it did: TensoRF's app_rank 48 against the config's 16). Every hyper-parameter is a
    # required keyword; what has a default describes a model's state or is derived.
    import inspect

    from pipeline.config import TRAINER_KEYS
    from pipeline.models import MODELS

    params = inspect.signature(MODELS[name].__init__).parameters
    required = {p for p, v in params.items() if p != "self" and v.default is inspect.Parameter.empty}
    optional = {p for p, v in params.items() if v.default is not inspect.Parameter.empty}
    config_keys = set(load_defaults()[name]) - set(TRAINER_KEYS)
    derived = {"nerf": {"input_scale"}, "tensorf": {"mask_aabb", "mask_resolution", "faint", "num_images"}}[name]
    state = {"tensorf": {"aabb", "resolution"}}.get(name, set())
    assert required - state == config_keys, "constructor and workflow/config.yaml disagree"
    assert optional == derived, f"defaults in the constructor: {sorted(optional - derived)}"


def test_the_schema_lists_the_registered_models():
    from pipeline.config import SCHEMA, load_yaml
    from pipeline.models import MODELS

    schema = load_yaml(SCHEMA)
    assert set(schema["$defs"]["settings"]["properties"]["model"]["enum"]) == set(MODELS)
