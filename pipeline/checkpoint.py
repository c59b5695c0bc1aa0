"""Checkpoints and devices: what every stage that touches a trained model shares.

A checkpoint is a plain dict of tensors and values (``torch.save``), read back without running
pickled code. The train stage writes two kinds: ``checkpoints/last.pt`` (resumable: weights,
optimizer, step, settings' fingerprint) and ``model.pt`` (final: weights, ``model_name``,
``model_spec``, ``image_size``, settings). ``evaluate``, ``export`` and the benchmarks only read.
"""

from __future__ import annotations

import io
from pathlib import Path

import torch

from pipeline import PipelineError
from pipeline.io import atomic_file
from pipeline.models import MODELS, RadianceModel

STAGE = "checkpoint"


def pick_device(name: str) -> torch.device:
    """``auto`` (CUDA when visible) | ``cpu`` | ``cuda``: a clear error when CUDA is asked for but absent."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise PipelineError(STAGE, "device: cuda was asked for but no CUDA device is visible; set device: auto or cpu")
    return torch.device(name)


def save_state(path: Path, state: dict) -> None:
    """Write ``state`` to ``path`` atomically."""
    # Serialise in memory first so a full disk fails before the old checkpoint is replaced.
    buffer = io.BytesIO()
    torch.save(state, buffer)
    with atomic_file(path) as tmp:
        tmp.write_bytes(buffer.getvalue())


def load_state(path: Path) -> dict:
    """A checkpoint, loaded without running any pickled code (``weights_only=True``)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise PipelineError(
            STAGE,
            f"cannot load checkpoint {path}: {exc}. A checkpoint holds "
            "only tensors and plain values; delete it to start over.",
        ) from None


def model_from_state(state: dict, path: Path | str = "the checkpoint") -> RadianceModel:
    """Rebuild the model a checkpoint dict describes (``model_name``, ``model_spec``, ``model``).

    A checkpoint from an older layout that this code cannot rebuild fails with a message that
    names it and says to retrain, instead of a bare KeyError or a size mismatch."""
    name = state.get("model_name")
    if name not in MODELS:
        raise PipelineError(
            STAGE,
            f"{path} is not a model this version can load (model "
            f"{name!r}; known: {', '.join(MODELS)}). Retrain it: delete it "
            "and rerun the train stage.",
        )
    try:
        cls = MODELS[name]
        model = cls(**{**cls.legacy_spec, **state["model_spec"]})
        model.load_state_dict(state["model"])
    except (KeyError, TypeError, RuntimeError) as exc:
        detail = " ".join(str(exc).split())[:200]  # one line: load_state_dict lists mismatches on many
        raise PipelineError(
            STAGE,
            f"{path} was written by an older version of the {name} model "
            f"and cannot be loaded ({type(exc).__name__}: {detail}). "
            "Retrain it: delete it and rerun the train stage.",
        ) from None
    return model


def load_model(path: Path | str) -> tuple[RadianceModel, dict]:
    """(model, state) of a ``model.pt`` or checkpoint file, on the CPU, in eval mode."""
    state = load_state(Path(path))
    return model_from_state(state, path).eval(), state
