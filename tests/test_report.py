"""results/<scene>/report.html: written by the scene_report stage, self-contained, every link resolving.

Real stages throughout: a tiny NeRF trained and evaluated on Lego, and a synthetic capture
taken through extract_frames -> sfm -> to_transforms (which also checks the COLMAP text model
and the PLY of sparse points that sfm writes).
"""

from __future__ import annotations

import base64
import html
import json
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from pipeline.io import read_ply
from pipeline.report import read_benchmarks
from pipeline.train import train
from tests.capture_fixtures import default_settings, write_orbit_video
from tests.conftest import scene_results

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# What Snakemake's `benchmark:` writes (header and one row, as in a real run).
BENCHMARK_HEADER = "s\th:m:s\tmax_rss\tmax_vms\tmax_uss\tmax_pss\tio_in\tio_out\tmean_load\tcpu_time\n"


class Page(HTMLParser):
    """The parts of a report the tests look at: links, section ids and titles, table cells."""

    def __init__(self, text: str):
        super().__init__()
        self.links: list[tuple[str, str, str]] = []  # (tag, attribute, value)
        self.sections: list[str] = []
        self.titles: list[str] = []
        self.cells: list[str] = []
        self._capture: str | None = None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        for name, value in attrs:
            if name in ("src", "href", "poster") and value is not None:
                self.links.append((tag, name, value))
        if tag == "section":
            self.sections.append(dict(attrs)["id"])
        if tag in ("h2", "h3", "h4", "td", "th"):
            self._capture = tag
            self._text = ""

    def handle_data(self, data):
        if self._capture:
            self._text += data

    def handle_endtag(self, tag):
        if tag == self._capture:
            (self.titles if tag in ("h2", "h3", "h4") else self.cells).append(self._text.strip())
            self._capture = None


def check_links(report: Path) -> Page:
    """Every src/href/poster of the page is an embedded PNG or a file inside the results folder."""
    page = Page(report.read_text())
    assert page.links, "the report links nothing"
    for tag, attr, value in page.links:
        if value.startswith("data:"):
            assert value.startswith("data:image/png;base64,"), value[:40]
            assert base64.b64decode(value.split(",", 1)[1]).startswith(PNG_MAGIC)
            continue
        assert "://" not in value and not value.startswith("/"), f"{tag} {attr}={value} is not a relative path"
        target = (report.parent / value).resolve()
        assert target.is_relative_to(report.parent.resolve()), value
        assert target.is_file(), f"<{tag} {attr}={value!r}> points at a missing file"
    return page


@pytest.fixture(scope="module")
def lego_result(lego_dir, tmp_path_factory):
    from pipeline.config import resolve
    from tests.conftest import TINY, make_lego_subset

    root = tmp_path_factory.mktemp("lego_report")
    data = make_lego_subset(lego_dir, root / "data", {"train": 6, "val": 1, "test": 3})
    settings = resolve(
        overrides=TINY + ["downscale=8", "train.iterations=12", "train.log_every=3", "evaluate.video_frames=3"]
    )
    train(data, root / "train", settings, progress=False)
    bench = root / "benchmarks"
    bench.mkdir()
    (bench / "train.tsv").write_text(BENCHMARK_HEADER + "12.50\t0:00:12\t850.25\t2000\t800\t810\t0\t1\t95\t11.9\n")
    (bench / "prepare_lego.tsv").write_text(BENCHMARK_HEADER + "1.00\t0:00:01\t90.5\t300\t80\t85\t0\t2\t50\t0.5\n")
    (bench / "evaluate.tsv").write_text(BENCHMARK_HEADER + "42\t0:00:42\t1200\t1\t1\t1\t0\t0\t1\t80\n")
    (bench / "render_video.tsv").write_text(BENCHMARK_HEADER + "9\t0:00:09\t1100\t1\t1\t1\t0\t0\t1\t17\n")
    (bench / "sfm.tsv").write_text(BENCHMARK_HEADER + "7\t0:00:07\t1\t1\t1\t1\t0\t0\t1\t1\n")  # not this scene's
    named = [bench / f"{stage}.tsv" for stage in ("render_video", "train", "prepare_lego", "evaluate")]
    results = root / "results"
    metrics = scene_results(
        root / "train" / "model.pt", data, results, settings, "lego", train_log=root / "train" / "train_log.csv",
        benchmarks=named,
    )  # fmt: skip
    return results / "lego", metrics


def test_lego_report_has_every_section_and_only_working_links(lego_result):
    out, metrics = lego_result
    page = check_links(out / "report.html")
    assert page.sections == ["metrics", "training", "cameras", "stages", "renders", "video"]
    assert "capture" not in page.sections  # Lego: no frames.json / sfm.json
    linked = {v for _, _, v in page.links if not v.startswith("data:")}
    views = metrics["views"]
    assert {f"renders/{v}.png" for v in views} | {f"depth/{v}.png" for v in views} <= linked
    assert {"video.mp4", "video_poster.png", "train_log.csv", "metrics.json", "run.json"} <= linked
    # The per-view table carries the numbers of metrics.json, and their mean.
    for row in metrics["per_view"]:
        i = page.cells.index(row["view"])
        assert page.cells[i + 1] == f"{row['psnr']:.3f}" and page.cells[i + 2] == f"{row['ssim']:.3f}"
    assert page.cells[page.cells.index("mean") + 1] == f"{metrics['psnr']:.3f}"
    # Stage benchmarks: the files named, in pipeline order (other files in the folder are not read).
    stages = [c for c in page.cells if c in ("prepare_lego", "sfm", "train", "evaluate", "render_video")]
    assert stages == ["prepare_lego", "train", "evaluate", "render_video"]
    for stage, figures in (("train", ["12.500", "850.250"]), ("evaluate", ["42.000", "1200.000"])):
        assert page.cells[page.cells.index(stage) + 1 : page.cells.index(stage) + 3] == figures
    assert "Lego" not in page.titles and "lego" in (out / "report.html").read_text().split("<h1>")[1][:20]


def test_report_page_is_written_inside_the_atomic_results_folder(lego_result):
    out, _ = lego_result
    assert (out / "report.html").stat().st_size > 10_000  # plots embedded, not linked
    assert not list(out.parent.glob(".lego.*"))  # no temporary left beside it


def test_benchmark_reader_averages_repeats(tmp_path):
    (tmp_path / "sfm.tsv").write_text(
        BENCHMARK_HEADER + "2\t0:00:02\t100\t1\t1\t1\t0\t0\t1\t1\n4\t0:00:04\t300\t1\t1\t1\t0\t0\t1\t3\n"
    )
    (tmp_path / "zeta.tsv").write_text(BENCHMARK_HEADER + "1\t0:00:01\tNA\t1\t1\t1\t0\t0\t1\t1\n")
    rows = read_benchmarks([tmp_path / "zeta.tsv", tmp_path / "sfm.tsv"])
    assert [r["stage"] for r in rows] == ["sfm", "zeta"]  # known stages first
    assert rows[0]["s"] == 3.0 and rows[0]["max_rss_mb"] == 200.0 and rows[0]["repeats"] == 2
    assert rows[1]["max_rss_mb"] is None


# ----------------------------------------------------------------------------- a capture


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """A synthetic video through the real capture stages (24 frames over a 120° arc)."""
    from pipeline.sfm import run_sfm
    from pipeline.transforms import colmap_to_transforms
    from pipeline.video import extract_frames

    scene = tmp_path_factory.mktemp("capture") / "clip"
    scene.mkdir()
    s = default_settings()
    write_orbit_video(scene / "video.mp4", 24, 320, 192, arc_deg=120.0)
    extract_frames(
        scene / "video.mp4", scene / "images", scene / "frames.json", dict(s["frames"], min_frames=10), progress=False
    )
    run_sfm(
        scene / "images",
        scene / "colmap",
        scene / "images_undistorted",
        s["sfm"],
        scene / "frames.json",
        progress=False,
        threads=2,
    )
    colmap_to_transforms(scene / "colmap", scene / "images_undistorted", scene, s["transforms"])
    return scene


def test_sfm_writes_the_model_as_colmap_text_and_the_points_as_ply(capture):
    import pycolmap

    sparse = capture / "colmap" / "sparse" / "0"
    for name in ("cameras", "images", "points3D"):
        assert (sparse / f"{name}.txt").stat().st_size > 0 and (sparse / f"{name}.bin").exists()
    text_only = capture.parent / "text_model"
    text_only.mkdir()
    for p in sparse.glob("*.txt"):
        (text_only / p.name).write_bytes(p.read_bytes())
    binary, text = pycolmap.Reconstruction(str(sparse)), pycolmap.Reconstruction(str(text_only))
    assert text.num_reg_images() == binary.num_reg_images() and text.num_points3D() == binary.num_points3D()
    cam_b, cam_t = next(iter(binary.cameras.values())), next(iter(text.cameras.values()))
    assert cam_t.model.name == cam_b.model.name and np.allclose(cam_t.params, cam_b.params)

    xyz, rgb = read_ply(capture / "colmap" / "points3D.ply")
    sfm = json.loads((capture / "colmap" / "sfm.json").read_text())
    assert xyz.shape == (sfm["points3D"], 3) and rgb.shape == (sfm["points3D"], 3) and rgb.dtype == np.uint8
    truth = np.array([p.xyz for p in binary.points3D.values()])
    nearest = np.linalg.norm(xyz[:, None] - truth[None], axis=2).min(axis=1)
    assert np.all(nearest <= 1e-6 * (1 + np.linalg.norm(xyz, axis=1)))  # the same points, as float32


def test_the_sharpness_plot_marks_blurry_frames_by_their_code_not_their_sentence():
    from pipeline.records import FrameRecord
    from pipeline.report import sharpness_plot

    def plot(reason: str, code: str) -> str:
        frames = [
            FrameRecord(
                i,
                i % 3 == 1,
                "sharpest in its window" if i % 3 == 1 else "a sharper frame in the same window was kept",
                "sharpest" if i % 3 == 1 else "sharper_in_window",
                time_s=i / 10,
                window=i // 3,
                sharpness=100.0 + 10 * (i % 3 == 1),
                contrast=20.0,
            )
            for i in range(12)
        ]
        frames[7] = FrameRecord(7, False, reason, code, time_s=0.7, window=2, sharpness=12.0, contrast=20.0)
        return sharpness_plot(frames)

    blurry = plot("sharpest in its window but blurry: below 0.35 x the median of its neighbours", "blurry")
    assert plot("dropped: far softer than its neighbours", "blurry") == blurry  # reworded: still crossed
    assert plot("sharpest in its window but blurry", "sharper_in_window") != blurry  # the word alone: not


def test_capture_report_shows_frames_sfm_attempts_appearance_and_sparse_points(capture, tiny_settings, tmp_path):
    from tests.conftest import TINY_TENSORF

    # The fast model (what captures train by default): unbounded, with per-image appearance codes.
    settings = tiny_settings(
        *TINY_TENSORF,
        "downscale=4",
        "train.iterations=6",
        "train.log_every=2",
        "evaluate.video_frames=2",
        "background=black",
    )
    train(capture, tmp_path / "train", settings, progress=False)
    out = tmp_path / "results" / "clip"
    scene_results(
        tmp_path / "train" / "model.pt",
        capture,
        tmp_path / "results",
        settings,
        "clip",
        train_log=tmp_path / "train" / "train_log.csv",
        frames_json=capture / "frames.json",
        sfm_json=capture / "colmap" / "sfm.json",
        points_ply=capture / "colmap" / "points3D.ply",
    )
    page = check_links(out / "report.html")
    assert page.sections == ["metrics", "training", "cameras", "capture", "renders", "video"]
    assert {"Frame selection", "Structure from motion (COLMAP)"} <= set(page.titles)
    sfm = json.loads((capture / "colmap" / "sfm.json").read_text())
    cells = page.cells
    assert cells[cells.index("registered frames") + 1].startswith(f"{sfm['registered']} of {sfm['total']}")
    assert cells[cells.index("sparse points") + 1] == str(sfm["points3D"])
    assert cells[cells.index("kept") + 1] == str(json.loads((capture / "frames.json").read_text())["summary"]["kept"])
    assert f"{sfm['points3D']} sparse points" in (out / "report.html").read_text()
    # Every SfM attempt as a row: its change, its frames registered, which was kept.
    assert any(t.startswith("Attempts") for t in page.titles)
    for a in sfm["attempts"]:
        assert a["change"] in cells and f"{a['registered']} of {sfm['total']}" in cells
        assert a["described"] and a["described"] in cells  # its settings, as the sfm stage describes them
    assert cells.count("kept") >= 1 + len([a for a in sfm["attempts"] if a["kept"]])  # frames' "kept" row too
    # The appearance protocol and both right-half scores.
    metrics = json.loads((out / "metrics.json").read_text())
    assert "Per-image appearance (right half of each test view)" in page.titles
    assert html.escape(metrics["appearance"]["protocol"]) in (out / "report.html").read_text()
    assert f"{metrics['appearance']['psnr_right_fitted']:.3f}"[:5] in " ".join(cells)


def test_the_camera_plot_draws_each_pyramid_from_its_centre_to_its_image_corners():
    """Each camera's eight lines: centre to the four image-corner rays at the pyramid's depth
    (OpenGL: the camera looks down its −z axis, +y up), then the four edges between them."""
    from pipeline.report import _frustum_lines

    K = np.array([[50.0, 0, 40], [0, 50.0, 30], [0, 0, 1]])  # 80 × 60 pixels, principal point centred
    c2w = np.tile(np.eye(4), (2, 1, 1))
    c2w[1, :3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # turned 90° about y: looks down −x
    c2w[1, :3, 3] = [1.0, 2.0, 3.0]
    lines = _frustum_lines(c2w, K, 80, 60, 2.0)
    assert lines.shape == (2, 8, 2, 3)
    # Camera 0 at the origin: the top-left image corner lies up and to the left, 2 ahead (−z).
    corners = np.array([[-1.6, 1.2, -2.0], [1.6, 1.2, -2.0], [1.6, -1.2, -2.0], [-1.6, -1.2, -2.0]])
    np.testing.assert_allclose(lines[0, :4, 0], 0.0)
    np.testing.assert_allclose(lines[0, :4, 1], corners)
    np.testing.assert_allclose(lines[0, 4:, 0], corners)
    np.testing.assert_allclose(lines[0, 4:, 1], np.roll(corners, -1, axis=0))
    # Camera 1: the same pyramid turned and moved with it.
    moved = corners @ c2w[1, :3, :3].T + c2w[1, :3, 3]
    np.testing.assert_allclose(lines[1, :4, 0], np.broadcast_to(c2w[1, :3, 3], (4, 3)))
    np.testing.assert_allclose(lines[1, :4, 1], moved, atol=1e-12)
    np.testing.assert_allclose(lines[1, 4:, 1], np.roll(moved, -1, axis=0), atol=1e-12)
