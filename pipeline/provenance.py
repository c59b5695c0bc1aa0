"""What a result was made with: package versions, the torch runtime and the settings, recorded
beside it.

Same commit, data, settings and seed give bit-identical weights on a CPU only with the same
:func:`runtime` too: the thread count changes how sums are split (and so their rounding), the
CPU's vector unit (``cpu_capability``) picks other kernels, and on CUDA atomic additions in
backward passes (``grid_sample``'s, which the fast model uses) come in a different order every
run, so CUDA runs agree only to rounding.
"""

from __future__ import annotations

import platform
import sys
from importlib import metadata


def versions() -> dict[str, str]:
    """Versions of the pipeline and the libraries that decide its numbers."""
    import cv2
    import numpy
    import torch

    import pipeline

    out = {
        "pipeline": pipeline.__version__,
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "opencv": cv2.__version__,
        "platform": platform.platform(),
    }
    for dist in ("pycolmap", "snakemake", "scikit-image", "imageio-ffmpeg"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    out["cuda"] = torch.version.cuda if torch.cuda.is_available() else None
    return out


def runtime(device=None) -> dict:
    """The torch facts, besides versions, that decide whether two runs agree bit for bit.

    ``device``: the torch device the run uses (None: not known). Plain values only, so the
    dict can sit in a checkpoint loaded with ``weights_only=True``.
    """
    import torch

    device = torch.device(device) if device is not None else None
    cuda = device is not None and device.type == "cuda"
    return {
        "torch": str(torch.__version__),  # a str subclass weights_only loading refuses
        "device": str(device) if device is not None else None,
        "threads": torch.get_num_threads(),
        "interop_threads": torch.get_num_interop_threads(),
        "cpu_capability": str(torch.backends.cpu.get_cpu_capability()),
        "cuda": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version() if cuda else None,
        "gpu": torch.cuda.get_device_name(device) if cuda else None,
        "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
        "cudnn_deterministic": bool(torch.backends.cudnn.deterministic),
        "cudnn_benchmark": bool(torch.backends.cudnn.benchmark),
    }
