"""What a result was made with: package versions and the settings, recorded beside it."""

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

    out = {"pipeline": pipeline.__version__, "python": sys.version.split()[0], "torch": torch.__version__,
           "numpy": numpy.__version__, "opencv": cv2.__version__, "platform": platform.platform()}
    for dist in ("pycolmap", "snakemake", "scikit-image", "imageio-ffmpeg"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    out["cuda"] = torch.version.cuda if torch.cuda.is_available() else None
    return out
