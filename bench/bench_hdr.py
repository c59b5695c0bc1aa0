"""An iPhone-style HDR (HLG) clip through extract_frames: its colours against the SDR original.

    python bench/bench_hdr.py                     # kitchen photos -> docs/figures/hdr_tone_mapping.jpg
    python bench/bench_hdr.py --photos DIR --frames 6 --out hdr.jpg

Makes an SDR clip of a few real photos (the shared kitchen capture by default), re-encodes it
the way an iPhone records HDR (HEVC Main 10, BT.2020 primaries, HLG transfer, tagged in the
container; ``tests/capture_fixtures.py::write_hlg_copy``), then decodes the HLG clip twice: as it is
(OpenCV, what a pipeline unaware of the transfer gets) and through ``extract_frames`` (which
reads the tags and tone-maps to SDR BT.709). Prints the mean absolute error of each against the
SDR frames (0-255 per channel) and saves one frame of each side by side: original | as decoded |
tone-mapped.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import imageio.v3 as iio  # noqa: E402
import numpy as np  # noqa: E402

from pipeline import config, video  # noqa: E402
from tests.capture_fixtures import write_hlg_copy  # noqa: E402

KITCHEN = ROOT.parent / "shared" / "data" / "captures" / "kitchen" / "photos"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=Path, default=KITCHEN)
    parser.add_argument("--frames", type=int, default=6, help="photos in the clip (one frame each)")
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "hdr_tone_mapping.jpg")
    args = parser.parse_args()

    photos = sorted(p for p in args.photos.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))[: args.frames]
    if not photos:
        parser.error(f"no photos in {args.photos}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        first = iio.imread(photos[0])[..., :3]
        height = round(first.shape[0] * args.width / first.shape[1] / 2) * 2
        frames = [
            cv2.resize(iio.imread(p)[..., :3], (args.width, height), interpolation=cv2.INTER_AREA) for p in photos
        ]
        iio.imwrite(tmp / "sdr.mp4", np.stack(frames), fps=1, codec="libx264", quality=10, macro_block_size=2)
        write_hlg_copy(tmp / "sdr.mp4", tmp / "hlg.mov")
        settings = config.resolve(
            overrides=[f"frames.target={len(frames)}", "frames.blur_ratio=0", "frames.min_frames=2"]
        )["frames"]
        video.extract_frames(tmp / "sdr.mp4", tmp / "ref", tmp / "ref.json", settings, progress=False)
        report = video.extract_frames(tmp / "hlg.mov", tmp / "mapped", tmp / "mapped.json", settings, progress=False)
        original = np.stack([iio.imread(p)[..., :3] for p in sorted((tmp / "ref").glob("*.png"))]).astype(float)
        mapped = np.stack([iio.imread(p)[..., :3] for p in sorted((tmp / "mapped").glob("*.png"))]).astype(float)
        capture, naive = cv2.VideoCapture(str(tmp / "hlg.mov")), []
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            naive.append(bgr[..., ::-1])
        naive = np.stack(naive[: len(original)]).astype(float)
    colour = report["source"]["colour"]
    print(
        f"HLG clip of {len(original)} frames at {args.width}x{height}: transfer {colour['transfer']}, "
        f"primaries {colour['primaries']}, tone-mapped: {colour['tone_mapped']}"
    )
    print(
        f"mean |error| against the SDR frames: decoded as it is {np.abs(naive - original).mean():.1f}, "
        f"through extract_frames {np.abs(mapped - original).mean():.1f} (0-255)"
    )
    panel = np.concatenate([original[0], naive[0], mapped[0]], axis=1).clip(0, 255).astype(np.uint8)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(args.out, panel, quality=85)
    print(f"wrote {args.out} (SDR original | HLG decoded as it is | HLG through extract_frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
