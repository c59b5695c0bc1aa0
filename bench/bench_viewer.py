"""The browser viewer in a real browser: time to the first frame, render seconds per level, and a
screenshot.

    python bench/bench_viewer.py results/lego                       # docs/figures/viewer_lego.jpg
    python bench/bench_viewer.py results/demo --resolution 640 --out shot.png
    python bench/bench_viewer.py --model run/model.pt --data data/kitchen
    python bench/bench_viewer.py results/lego --show mesh --hide field cameras --out mesh.jpg

Serves the scene with ``pipeline.viewer`` (as ``python -m pipeline view`` does) on 127.0.0.1,
opens it in headless Chromium (``tests/browser.py``: SwiftShader WebGL, no GPU), waits for the
full-size frame, then prints each frame the page received (size, level, render seconds) and the
seconds from opening the page to its first and its sharp frame, and saves a screenshot of the
page (``--show``/``--hide`` switch layers: the export's mesh alone is a browser's preview of the
GLB file, read by three.js's loader). The page's own camera is the viewer's start view (behind
and above the first training camera, looking at the scene centre). Run it alone: other load
changes every figure.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from pipeline import config, viewer  # noqa: E402
from tests.browser import Browser, wait_for  # noqa: E402

# The "software WebGL" notice viser shows in a GPU-less browser covers the scene in a picture.
DISMISS_NOTICES = "document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("target", nargs="?", help="results/<scene>")
    parser.add_argument("--model", default=None)
    parser.add_argument("--data", default=None)
    parser.add_argument("--resolution", type=int, default=640, help="longer side of the sharp render")
    parser.add_argument("--window", default="1280x720", help="browser window, WIDTHxHEIGHT")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--export", default=None, help="export folder (default: results/export/<scene> if made)")
    layers = ", ".join(k.replace(" ", "_") for k in viewer.DEFAULT_LAYERS)
    parser.add_argument("--show", nargs="*", default=[], help=f"layers to switch on ({layers})")
    parser.add_argument("--hide", nargs="*", default=[], help="layers to switch off")
    parser.add_argument(
        "--out", type=Path, default=None, help="screenshot, .png or .jpg (default docs/figures/viewer_<scene>.jpg)"
    )
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    model, data = viewer.resolve_inputs(args.target, args.model, args.data)
    scene = viewer.load_scene(model, data, config.resolve(), viewer.export_folder(args.target, args.export))
    out = args.out or ROOT / "docs" / "figures" / f"viewer_{scene.name}.jpg"
    width, height = (int(v) for v in args.window.split("x"))
    switches = {**{name: True for name in args.show}, **{name: False for name in args.hide}}
    v = viewer.serve(scene, port=0, long_side=args.resolution, **switches)
    try:
        t0 = time.perf_counter()
        with Browser(v.url, width, height) as browser:
            t_first = t_sharp = float("nan")
            if v.layers["field"]:
                wait_for(lambda: v.frames, 300, "the first frame")
                t_first = time.perf_counter() - t0
                last = len(viewer.LEVELS) - 1
                wait_for(lambda: any(f.level == last for f in v.frames), 600, "the full-size frame")
                t_sharp = time.perf_counter() - t0
            else:
                time.sleep(5.0)  # the page loads the scene's files
            time.sleep(2.0)  # the browser draws the frame a moment after it arrives
            browser.call("Runtime.evaluate", expression=DISMISS_NOTICES)
            time.sleep(0.5)
            out.parent.mkdir(parents=True, exist_ok=True)
            browser.screenshot(out)
    finally:
        v.stop()
    print(f"{scene.name}: {len(scene.names)} training cameras, device {scene.device}, {args.threads} threads")
    print(f"{'frame':>5} {'size':>10} {'level':>6} {'render s':>9}")
    for i, f in enumerate(v.frames):
        print(f"{i:>5} {f'{f.width}x{f.height}':>10} {f.level + 1:>6} {f.seconds:>9.3f}")
    print(f"page opened -> first frame {t_first:.2f} s, -> full-size frame {t_sharp:.2f} s; screenshot {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
