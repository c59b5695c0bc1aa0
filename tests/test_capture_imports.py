"""The capture half (frames, SfM, transforms, Lego, report, file formats) imports without torch:
a machine that only prepares datasets, or the report, never pays for importing it."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO

CAPTURE_MODULES = (
    "pipeline.video",
    "pipeline.sfm",
    "pipeline.transforms",
    "pipeline.lego",
    "pipeline.report",
    "pipeline.io",
    "pipeline.geometry",
    "pipeline.records",
    "pipeline.synthetic",
    "pipeline.cameras",
)


def test_importing_the_capture_half_does_not_import_torch(subprocess_env):
    # A fresh interpreter: this test process has imported torch long ago.
    code = (
        "import importlib, sys\n"
        f"for name in {CAPTURE_MODULES!r}:\n"
        "    importlib.import_module(name)\n"
        "    if 'torch' in sys.modules:\n"
        "        sys.exit(f'importing {name} imported torch')\n"
        "print('ok')\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code],
        check=False,
        cwd=REPO,
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr or done.stdout
