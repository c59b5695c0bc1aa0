"""video2nerf: a reproducible pipeline from a phone video to novel views.

Stages (each also ``python -m pipeline <stage>``): ``prepare_lego``, ``train``, ``evaluate``
(and, for captures, ``extract_frames``, ``sfm``, ``to_transforms``).
"""

__version__ = "0.1.0"


class PipelineError(RuntimeError):
    """An error meant for a person: it names the stage, the file and what to do.

    The CLI prints it without a traceback and exits with status 1.
    """

    def __init__(self, stage: str, message: str):
        self.stage = stage
        super().__init__(f"[{stage}] {message}")
