"""extract_frames: even, sharp frame selection from real videos (OpenCV), photos, and bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from capture_fixtures import default_settings, write_hlg_copy, write_orbit_photos, write_orbit_video

from pipeline import PipelineError, synthetic, video


def frames_settings(**overrides) -> dict:
    return {**default_settings()["frames"], **overrides}


def decode_all(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, frame = cap.read()
        if not ok:
            return out
        out.append(frame)


@pytest.fixture(scope="module")
def orbit_views():
    """30 small views along part of the orbit (RGB uint8, 90×160)."""
    _, views = synthetic.render_orbit(30, 160, 90, arc_deg=60.0)
    return list(views)


@pytest.fixture(scope="module")
def blurry_video(tmp_path_factory, orbit_views):
    """30 frames in 10 windows of 3: in every window only the middle frame is sharp, except
    window 4, whose frames are all heavily blurred."""
    frames = []
    for i, view in enumerate(orbit_views):
        window, pos = divmod(i, 3)
        if window == 4:
            view = cv2.GaussianBlur(view, (0, 0), 3.0)
        elif pos != 1:
            view = cv2.GaussianBlur(view, (0, 0), 1.0)
        frames.append(view)
    path = tmp_path_factory.mktemp("blurry") / "video.mp4"
    synthetic.write_video(frames, path, 160, 90, fps=10)
    return path


def test_keeps_the_sharpest_frame_per_window_and_drops_a_blurry_window(blurry_video, tmp_path):
    report = video.extract_frames(
        blurry_video,
        tmp_path / "images",
        tmp_path / "frames.json",
        frames_settings(target=10, min_frames=5),
        progress=False,
    )
    kept = [f for f in report["frames"] if f["kept"]]
    assert [f["index"] for f in kept] == [1, 4, 7, 10, 16, 19, 22, 25, 28]  # window 4 (12-14) dropped
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == [f"frame_{k:05d}.png" for k in range(9)]
    assert [f["file"] for f in kept] == [f"frame_{k:05d}.png" for k in range(9)]
    dropped = [f for f in report["frames"] if f["window"] == 4 and "blurry" in f["reason"]]
    assert len(dropped) == 1 and not dropped[0]["kept"]
    # Beside each sentence, its code: what programs (the report) match.
    assert [f["index"] for f in report["frames"] if f["reason_code"] == "blurry"] == [dropped[0]["index"]]
    assert all(
        f["reason_code"] == ("sharpest" if f["kept"] else "sharper_in_window")
        for f in report["frames"]
        if f is not dropped[0]
    )
    assert report["summary"] == {**report["summary"], "windows": 10, "kept": 9, "dropped_blurry": 1}
    assert report["frames"][3]["time_s"] == pytest.approx(0.3, abs=1e-3)
    on_disk = json.loads((tmp_path / "frames.json").read_text())
    assert on_disk["frames"] == report["frames"] and len(on_disk["frames"]) == 30
    # blur_ratio 0 keeps every window.
    again = video.extract_frames(
        blurry_video,
        tmp_path / "all",
        tmp_path / "all.json",
        frames_settings(target=10, min_frames=5, blur_ratio=0.0),
        progress=False,
    )
    assert again["summary"]["kept"] == 10


def test_resizes_to_max_side_and_spreads_frames_evenly(blurry_video, tmp_path):
    report = video.extract_frames(
        blurry_video,
        tmp_path / "images",
        tmp_path / "frames.json",
        frames_settings(target=5, max_side=80, min_frames=2, blur_ratio=0.0),
        progress=False,
    )
    first = cv2.imread(str(tmp_path / "images" / "frame_00000.png"))
    assert first.shape == (45, 80, 3) and report["summary"]["size"] == [80, 45]
    assert [f["window"] for f in report["frames"] if f["kept"]] == [0, 1, 2, 3, 4]
    assert all(f["window"] == f["index"] // 6 for f in report["frames"])


def test_extraction_is_bit_identical_across_runs(blurry_video, tmp_path):
    settings = frames_settings(target=10, min_frames=5)
    a = video.extract_frames(blurry_video, tmp_path / "a", tmp_path / "a.json", settings, progress=False)
    b = video.extract_frames(blurry_video, tmp_path / "b", tmp_path / "b.json", settings, progress=False)
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "b").iterdir()) and names
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert a["frames"] == b["frames"]


def test_rotation_metadata_gives_upright_frames(tmp_path):
    # A landscape-coded clip tagged "display rotated by 90°", as portrait phone videos are.
    import imageio_ffmpeg

    frames = []
    for i in range(6):
        im = np.zeros((64, 128, 3), np.uint8)
        im[:, :32] = 255  # white band on the left
        im[:8, :, 2] = 200 + 10 * i
        frames.append(im)
    plain = tmp_path / "plain.mp4"
    synthetic.write_video(frames, plain, 128, 64, fps=6)
    tagged = tmp_path / "video.mov"
    subprocess.run(
        [
            imageio_ffmpeg.get_ffmpeg_exe(),
            "-y",
            "-loglevel",
            "error",
            "-display_rotation",
            "90",
            "-i",
            str(plain),
            "-c",
            "copy",
            str(tagged),
        ],
        check=True,
    )
    report = video.extract_frames(
        tagged,
        tmp_path / "images",
        tmp_path / "frames.json",
        frames_settings(target=3, min_frames=2, blur_ratio=0.0),
        progress=False,
    )
    assert report["source"]["rotation_deg"] in (90.0, 270.0)
    out = cv2.imread(str(tmp_path / "images" / "frame_00000.png"))
    assert out.shape == (128, 64, 3)  # portrait, as a player shows it
    source = decode_all(plain)[report["frames"][[f["kept"] for f in report["frames"]].index(True)]["index"]]
    # display_rotation 90 is counter-clockwise: the left band ends up at the bottom.
    assert np.array_equal(out, np.rot90(source, k=1))
    assert out[-20:].mean() > 200 and out[:20, :, 1].mean() < 30


def test_photo_folder_names_survive(tmp_path):
    photos = tmp_path / "photos"
    write_orbit_photos(photos, 4, 96, 64, prefix="IMG_")
    (photos / "notes.txt").write_text("not a photo")
    report = video.extract_frames(
        photos,
        tmp_path / "images",
        tmp_path / "frames.json",
        frames_settings(min_frames=2, max_side=64),
        progress=False,
    )
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == [f"IMG_{i:03d}.png" for i in range(4)]
    assert [(f["source"], f["file"]) for f in report["frames"]] == [
        (f"IMG_{i:03d}.jpg", f"IMG_{i:03d}.png") for i in range(4)
    ]
    assert cv2.imread(str(tmp_path / "images" / "IMG_000.png")).shape == (43, 64, 3)
    assert report["source"]["kind"] == "photos"
    assert {f["reason_code"] for f in report["frames"]} == {"photo"}


def test_exif_orientation_is_applied(tmp_path):
    from PIL import Image

    photos = tmp_path / "photos"
    photos.mkdir()
    pixels = np.zeros((64, 96, 3), np.uint8)
    pixels[:, :20] = 255  # white band on the left of the stored pixels
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90° clockwise to view"
    for i in range(2):
        Image.fromarray(pixels).save(photos / f"P{i}.jpg", exif=exif.tobytes(), quality=95)
    video.extract_frames(
        photos, tmp_path / "images", tmp_path / "frames.json", frames_settings(min_frames=2), progress=False
    )
    out = cv2.imread(str(tmp_path / "images" / "P0.png"))
    assert out.shape == (96, 64, 3)  # upright: portrait
    assert out[:15].mean() > 200 and out[-30:].mean() < 30  # the left band is now on top


def test_an_hdr_video_is_tone_mapped_to_the_colours_of_its_sdr_original(tmp_path):
    """An HLG clip decoded as it is comes out washed out; extract_frames detects the transfer,
    tone-maps it and gets frames close to the SDR clip it was made from."""
    write_orbit_video(tmp_path / "sdr.mp4", 12, 320, 180)
    write_hlg_copy(tmp_path / "sdr.mp4", tmp_path / "hlg.mov")
    assert video.video_colour(tmp_path / "sdr.mp4")["hdr"] is False
    colour = video.video_colour(tmp_path / "hlg.mov")
    assert colour["hdr"] and colour["transfer"] == "arib-std-b67" and colour["primaries"] == "bt2020"
    settings = frames_settings(target=12, blur_ratio=0.0, min_frames=2)
    ref = video.extract_frames(tmp_path / "sdr.mp4", tmp_path / "ref", tmp_path / "ref.json", settings, progress=False)
    report = video.extract_frames(
        tmp_path / "hlg.mov", tmp_path / "images", tmp_path / "frames.json", settings, progress=False
    )
    assert report["source"]["colour"]["tone_mapped"] and not ref["source"]["colour"]["tone_mapped"]
    assert report["summary"]["kept"] == ref["summary"]["kept"] == 12 and report["summary"]["size"] == [320, 180]
    mapped = np.stack([cv2.imread(str(p)) for p in sorted((tmp_path / "images").glob("*.png"))]).astype(float)
    original = np.stack([cv2.imread(str(p)) for p in sorted((tmp_path / "ref").glob("*.png"))]).astype(float)
    naive = np.stack(decode_all(tmp_path / "hlg.mov")).astype(float)  # what OpenCV alone makes of it
    naive_error, mapped_error = np.abs(naive - original).mean(), np.abs(mapped - original).mean()
    assert naive_error > 25 and mapped_error < 0.6 * naive_error, (naive_error, mapped_error)


def swapped_primaries_icc() -> bytes:
    """A minimal ICC v2 RGB profile: sRGB's primaries (D50-adapted) with red and green
    swapped, gamma 2.2. A pure red pixel in it is sRGB's pure green: a conversion that is
    skipped, or done the wrong way round, cannot go unseen."""
    import struct

    def s15(v: float) -> bytes:
        return struct.pack(">i", round(v * 65536))

    def xyz(x: float, y: float, z: float) -> bytes:
        return b"XYZ " + bytes(4) + s15(x) + s15(y) + s15(z)

    text = b"swapped primaries\0"
    desc = b"desc" + bytes(4) + struct.pack(">I", len(text)) + text + bytes(8) + bytes(3) + bytes(67)
    curve = b"curv" + bytes(4) + struct.pack(">IH", 1, round(2.2 * 256)) + bytes(2)
    red, green, blue = (0.4361, 0.2225, 0.0139), (0.3851, 0.7169, 0.0971), (0.1431, 0.0606, 0.7141)
    tags = [
        (b"desc", desc),
        (b"wtpt", xyz(0.9642, 1.0, 0.8249)),
        (b"rXYZ", xyz(*green)),
        (b"gXYZ", xyz(*red)),
        (b"bXYZ", xyz(*blue)),
        (b"rTRC", curve),
        (b"gTRC", curve),
        (b"bTRC", curve),
        (b"cprt", b"text" + bytes(4) + b"none\0"),
    ]
    offset = 128 + 4 + 12 * len(tags)
    table, data = b"", b""
    for sig, body in tags:
        body += bytes(-len(body) % 4)
        table += sig + struct.pack(">II", offset + len(data), len(body))
        data += body
    size = offset + len(data)
    header = (
        struct.pack(">I", size)
        + b"lcms"
        + struct.pack(">I", 0x02100000)
        + b"mntrRGB XYZ "
        + bytes(12)
        + b"acsp"
        + bytes(24)
        + struct.pack(">I", 0)
        + s15(0.9642)
        + s15(1.0)
        + s15(0.8249)
        + bytes(48)
    )
    return header + struct.pack(">I", len(tags)) + table + data


def save_photo(path: Path, rgb: np.ndarray, **info) -> None:
    """Save ``rgb`` (H, W, 3 uint8) as a JPEG or, by suffix, a HEIC (pillow-heif's encoder)."""
    from PIL import Image

    if path.suffix.lower() in (".heic", ".heif"):
        import pillow_heif

        pillow_heif.register_heif_opener()
    Image.fromarray(rgb).save(path, quality=95, **info)


@pytest.mark.parametrize("suffix", [".heic", ".jpg"])
def test_photos_are_taken_upright_and_converted_to_srgb(tmp_path, suffix):
    """iPhone photos: HEIC by default, often with a Display P3 profile and an EXIF rotation.
    Each comes out upright and in sRGB: a red band saved under a profile whose red is sRGB's
    green comes out green, on top after the 90° EXIF rotation."""
    from PIL import Image

    photos = tmp_path / "photos"
    photos.mkdir()
    pixels = np.full((64, 96, 3), 40, np.uint8)
    pixels[:, :24] = (255, 0, 0)  # a "red" band on the left of the stored pixels
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90° clockwise to view"
    for i in range(2):
        save_photo(photos / f"IMG_{i}{suffix}", pixels, exif=exif.tobytes(), icc_profile=swapped_primaries_icc())
    report = video.extract_frames(
        photos, tmp_path / "images", tmp_path / "frames.json", frames_settings(min_frames=2), progress=False
    )
    assert [f["file"] for f in report["frames"]] == ["IMG_0.png", "IMG_1.png"]
    assert report["frames"][0]["colour"] == "swapped primaries, converted to sRGB"
    out = cv2.imread(str(tmp_path / "images" / "IMG_0.png"))[..., ::-1]  # RGB
    assert out.shape == (96, 64, 3)  # upright: portrait
    band = out[4:18, 8:56].reshape(-1, 3).mean(0)  # the band, now on top
    assert band[1] > 200 and band[0] < 60 and band[2] < 60, band  # sRGB green
    assert out[-30:].mean() < 80  # the rest stays dark


def test_a_heic_photo_without_a_profile_keeps_its_colours(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:, :32] = (200, 30, 30)
    for i in range(2):
        save_photo(photos / f"p{i}.HEIC", rgb)
    report = video.extract_frames(
        photos, tmp_path / "images", tmp_path / "frames.json", frames_settings(min_frames=2), progress=False
    )
    assert report["summary"]["kept"] == 2 and report["source"]["unsupported"] == []
    out = cv2.imread(str(tmp_path / "images" / "p0.png"))[..., ::-1].astype(int)
    assert out.shape == (48, 64, 3)
    assert np.abs(out[8:40, 4:28] - (200, 30, 30)).max() < 12  # HEVC is lossy, colours stay


def test_mixed_photo_sizes_and_duplicate_names_are_refused(tmp_path):
    photos = tmp_path / "photos"
    write_orbit_photos(photos, 3, 96, 64)
    cv2.imwrite(str(photos / "odd.jpg"), np.zeros((96, 64, 3), np.uint8))
    with pytest.raises(PipelineError, match=r"\[extract_frames\].*differ in size.*64x96: odd.jpg"):
        video.extract_frames(
            photos, tmp_path / "images", tmp_path / "frames.json", frames_settings(min_frames=2), progress=False
        )
    (photos / "odd.jpg").unlink()
    cv2.imwrite(str(photos / "IMG_000.png"), np.zeros((64, 96, 3), np.uint8))
    with pytest.raises(PipelineError, match="IMG_000.jpg and IMG_000.png"):
        video.extract_frames(
            photos, tmp_path / "images", tmp_path / "frames.json", frames_settings(min_frames=2), progress=False
        )
    assert not (tmp_path / "images").exists() and not (tmp_path / "frames.json").exists()


def test_the_default_minimum_is_what_the_later_stages_need(tmp_path):
    # 11 good photos (a facade, say) are plenty for COLMAP; the minimum follows to_transforms
    # (every 8th frame a test view) and training (7 views or more): 8, and the message says why.
    assert default_settings()["frames"]["min_frames"] == "auto"
    assert video.minimum_frames("auto")[0] == 8 and video.minimum_frames(20) == (20, "frames.min_frames is 20")
    write_orbit_photos(tmp_path / "eleven", 11, 96, 64)
    report = video.extract_frames(
        tmp_path / "eleven", tmp_path / "images", tmp_path / "frames.json", frames_settings(), progress=False
    )
    assert report["summary"]["kept"] == 11
    write_orbit_photos(tmp_path / "seven", 7, 96, 64)
    with pytest.raises(
        PipelineError,
        match=r"\[extract_frames\] .*seven has 7 readable photos; at least 8 are "
        r"needed \(the later stages need 8: every 8th frame becomes a test view "
        r"\(transforms.test_every\) and training needs 7 views or more",
    ):
        video.extract_frames(
            tmp_path / "seven", tmp_path / "images7", tmp_path / "frames7.json", frames_settings(), progress=False
        )


def test_find_capture_any_case_and_ambiguity(tmp_path):
    scene = tmp_path / "scene"
    assert video.find_capture(scene) == scene / "video.mp4"  # missing: Snakemake names it
    scene.mkdir()
    (scene / "VIDEO.MOV").write_bytes(b"")
    assert video.find_capture(scene) == scene / "VIDEO.MOV"
    (scene / "photos").mkdir()
    with pytest.raises(PipelineError, match="several captures"):
        video.find_capture(scene)
    (scene / "VIDEO.MOV").unlink()
    assert video.find_capture(scene) == scene / "photos"


def _no_outputs(tmp_path: Path) -> bool:
    """Nothing a later stage would trust, and no temporaries left beside the outputs."""
    return sorted(p.name for p in tmp_path.iterdir() if p.name not in ("src", "video.mp4")) == []


@pytest.mark.parametrize("case", ["missing", "not_a_video", "too_few"])
def test_bad_input_fails_clearly_and_writes_nothing(case, tmp_path, orbit_views):
    src = tmp_path / "video.mp4"
    settings = frames_settings(min_frames=20)
    if case == "not_a_video":
        src.write_text("this is a text file, not a video\n")
        expect = r"\[extract_frames\] cannot open .*video.mp4 as a video"
    elif case == "too_few":
        synthetic.write_video(orbit_views[:8], src, 160, 90)
        expect = (
            r"\[extract_frames\] .*video.mp4 has 8 frames, giving 8 usable frames; at least 20 are needed "
            r"\(frames.min_frames is 20\)"
        )
    else:
        expect = r"\[extract_frames\] video .*video.mp4 does not exist: put your clip at data/<scene>/video.mp4"
    with pytest.raises(PipelineError, match=expect):
        video.extract_frames(src, tmp_path / "images", tmp_path / "frames.json", settings, progress=False)
    assert _no_outputs(tmp_path)


def test_truncated_video_uses_what_it_can_then_fails_below_the_minimum(tmp_path, orbit_views):
    full = tmp_path / "src" / "full.mp4"
    full.parent.mkdir()
    synthetic.write_video(orbit_views, full, 160, 90)
    data = full.read_bytes()
    cut = tmp_path / "video.mp4"
    cut.write_bytes(data[: int(len(data) * 0.5)])  # a copy interrupted half-way
    report = video.extract_frames(
        cut,
        tmp_path / "images",
        tmp_path / "frames.json",
        frames_settings(target=30, min_frames=5, blur_ratio=0.0),
        progress=False,
    )
    src = report["source"]
    assert src["truncated"] and src["header_frame_count"] == 30 and 5 <= src["frames_read"] < 25
    assert report["summary"]["kept"] == src["frames_read"]
    shutil.rmtree(tmp_path / "images")
    (tmp_path / "frames.json").unlink()
    with pytest.raises(
        PipelineError,
        match=r"\[extract_frames\] .*video.mp4 is truncated: only \d+ of its 30 "
        r"frames could be decoded.*at least 28 are needed "
        r"\(frames.min_frames is 28\)",
    ):
        video.extract_frames(
            cut,
            tmp_path / "images",
            tmp_path / "frames.json",
            frames_settings(target=30, min_frames=28),
            progress=False,
        )
    assert _no_outputs(tmp_path)


def test_cli_runs_the_stage(blurry_video, tmp_path, subprocess_env):
    cmd = [
        sys.executable,
        "-m",
        "pipeline",
        "extract_frames",
        "--source",
        str(blurry_video),
        "--out",
        str(tmp_path / "images"),
        "--report",
        str(tmp_path / "frames.json"),
        "--config-json",
        json.dumps({"frames": frames_settings(target=10, min_frames=5)}),
        "--no-progress",
    ]
    done = subprocess.run(cmd, env=subprocess_env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert len(list((tmp_path / "images").iterdir())) == 9
    bad = subprocess.run(
        cmd[:5] + [str(tmp_path / "nope.mp4")] + cmd[6:],
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 1 and bad.stderr.startswith("error: [extract_frames] video")
    assert "Traceback" not in bad.stderr


@pytest.mark.slow
def test_4k_video_is_streamed_not_held(tmp_path, subprocess_env):
    """60 frames of 4K (25 MB each decoded) stay far below 1 GiB: frames are not accumulated."""
    src = tmp_path / "src" / "video.mp4"
    src.parent.mkdir()
    base = cv2.resize(
        synthetic.render_view(synthetic.orbit_cameras(1)[0], synthetic.intrinsics_for(480, 270, 50.0), 480, 270),
        (3840, 2160),
        interpolation=cv2.INTER_NEAREST,
    )
    frames = (np.roll(base, 16 * i, axis=1) for i in range(60))
    synthetic.write_video(frames, src, 3840, 2160, fps=30, extra_output_params=["-preset", "ultrafast"])
    # The peak of this process's own memory (VmHWM, kB): getrusage's ru_maxrss would also count
    # the parent's pages at the fork (1 GiB after the training tests of a full run).
    code = (
        "import sys, json; from pipeline import video;"
        "video.extract_frames(sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4]), progress=False);"
        "print(next(l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')))"
    )
    settings = json.dumps(frames_settings(target=60, blur_ratio=0.0))  # default max_side: 960
    done = subprocess.run(
        [sys.executable, "-c", code, str(src), str(tmp_path / "images"), str(tmp_path / "frames.json"), settings],
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    peak_mib = int(done.stdout.strip().splitlines()[-1]) / 1024
    assert len(list((tmp_path / "images").iterdir())) == 60
    print(f"\n4K extraction peak RSS: {peak_mib:.0f} MiB")
    assert peak_mib < 1024, f"peak RSS {peak_mib:.0f} MiB"  # holding the 60 frames alone would be 1.4 GiB
