"""frames.json and sfm.json as checked records (pipeline.records): what the writers write is a
record, what a reader is handed wrong is refused naming the file, the key and the stage to
rerun, and every human reason has a machine code beside it (derived from the sentence in files
written before the codes)."""

from __future__ import annotations

import copy
import json
import re

import cv2
import numpy as np
import pycolmap
import pytest

from pipeline import PipelineError, records, sfm, synthetic, video
from pipeline.records import (
    ATTEMPT_CHANGES,
    CAMERA_PROBLEMS,
    FRAME_REASONS,
    IMAGE_REASONS,
    FramesRecord,
    SfmRecord,
    code_of,
)
from tests.capture_fixtures import default_settings, sfm_record, write_orbit_photos


def frames_settings(**overrides) -> dict:
    return {**default_settings()["frames"], **overrides}


@pytest.fixture(scope="module")
def video_frames(tmp_path_factory):
    """frames.json of a real 30-frame video in 10 windows: the middle frame of each sharp, the
    others slightly blurred, window 4 heavily blurred (dropped)."""
    root = tmp_path_factory.mktemp("video")
    _, views = synthetic.render_orbit(30, 160, 90, arc_deg=60.0)
    frames = [
        cv2.GaussianBlur(v, (0, 0), 3.0) if i // 3 == 4 else v if i % 3 == 1 else cv2.GaussianBlur(v, (0, 0), 1.0)
        for i, v in enumerate(views)
    ]
    synthetic.write_video(frames, root / "video.mp4", 160, 90, fps=10)
    video.extract_frames(
        root / "video.mp4",
        root / "images",
        root / "frames.json",
        frames_settings(target=10, min_frames=5),
        progress=False,
    )
    return root


@pytest.fixture(scope="module")
def photo_frames(tmp_path_factory):
    """frames.json of a real folder of 6 photos and one file that is not a photo at all."""
    root = tmp_path_factory.mktemp("photos")
    write_orbit_photos(root / "photos", 6, 96, 64)
    (root / "photos" / "IMG_900.jpg").write_bytes(b"not a jpeg")
    video.extract_frames(
        root / "photos",
        root / "images",
        root / "frames.json",
        frames_settings(min_frames=2, max_side=64),
        progress=False,
    )
    return root


# ----------------------------------------------------------------------------- frames.json


def test_what_extract_frames_writes_is_a_frames_record_with_reason_codes(video_frames, photo_frames):
    clip = FramesRecord.read(video_frames / "frames.json", "sfm")
    assert clip.kind == "video" and len(clip.frames) == 30 and clip.summary["kept"] == 9
    codes = {f.index: f.reason_code for f in clip.frames}
    blurry = [i for i, c in codes.items() if c == "blurry"]
    assert len(blurry) == 1 and blurry[0] // 3 == 4  # window 4's best
    assert [i for i, c in codes.items() if c == "sharpest"] == [1, 4, 7, 10, 16, 19, 22, 25, 28]
    assert {c for i, c in codes.items() if i not in blurry and i % 3 != 1} == {"sharper_in_window"}
    assert sorted(clip.by_file()) == sorted(p.name for p in (video_frames / "images").iterdir())
    assert all(isinstance(f.time_s, float) and f.window == f.index // 3 for f in clip.frames)
    photos = FramesRecord.read(photo_frames / "frames.json", "sfm")
    assert photos.kind == "photos" and photos.summary["kept"] == 6
    assert [(f.source, f.reason_code) for f in photos.frames][-1] == ("IMG_900.jpg", "unreadable")
    assert {f.reason_code for f in photos.frames if f.kept} == {"photo"}
    # The code sits beside its sentence in the file, and each sentence opens as its table says.
    for root in (video_frames, photo_frames):
        for f in json.loads((root / "frames.json").read_text())["frames"]:
            assert list(f)[list(f).index("reason") + 1] == "reason_code"
            assert code_of(f["reason"], FRAME_REASONS) == f["reason_code"]


def test_a_frames_json_without_codes_reads_them_from_its_sentences(video_frames, photo_frames, tmp_path):
    for root in (video_frames, photo_frames):
        written = json.loads((root / "frames.json").read_text())
        old = copy.deepcopy(written)
        for f in old["frames"]:
            del f["reason_code"]
        (tmp_path / "frames.json").write_text(json.dumps(old))
        back = FramesRecord.read(tmp_path / "frames.json", "report")
        assert [f.reason_code for f in back.frames] == [f["reason_code"] for f in written["frames"]]
    old["frames"][0]["reason"] = "moved by hand"
    (tmp_path / "frames.json").write_text(json.dumps(old))
    with pytest.raises(
        PipelineError,
        match=r"^\[report\] .*frames\.json is not a frames\.json as extract_frames "
        r"writes it: frame 0 has no 'reason_code' and its reason 'moved by hand' "
        r"is not one this version knows\. .*rerun the extract_frames stage",
    ):
        FramesRecord.read(tmp_path / "frames.json", "report")


def _set(path: list, value):
    def edit(obj):
        *parents, last = path
        for key in parents:
            obj = obj[key]
        if value is KeyError:
            del obj[last]
        else:
            obj[last] = value

    return edit


@pytest.mark.parametrize(
    "edit, problem",
    [
        (_set(["frames", 2, "kept"], KeyError), "frame 2 has no 'kept'"),
        (_set(["summary", "kept"], "9"), "'kept' of 'summary' is \"9\", not an integer"),
        (_set(["frames", 0, "time_s"], None), "'time_s' of frame 0 is null, not a number"),
        (
            _set(["frames", 1, "reason_code"], "fuzzy"),
            "'reason_code' of frame 1 is \"fuzzy\", not one of blurry, sharpest, sharper_in_window, photo, unreadable",
        ),
        (_set(["source", "kind"], "drone"), "its source kind is 'drone', not one of video, photos"),
        (_set(["stage"], "sfm"), "its 'stage' is 'sfm', not 'extract_frames' (another stage's file?)"),
        (_set(["source", "colour", "hdr"], KeyError), "'source' 'colour' has no 'hdr'"),
    ],
)
def test_sfm_refuses_a_stale_or_edited_frames_json_before_running_colmap(video_frames, tmp_path, edit, problem):
    obj = json.loads((video_frames / "frames.json").read_text())
    edit(obj)
    bad = tmp_path / "frames.json"
    bad.write_text(json.dumps(obj))
    expect = (
        rf"^\[sfm\] {bad} is not a frames\.json as extract_frames writes it: {re.escape(problem)}\. "
        r"It comes from another version of the pipeline or was edited: rerun the extract_frames stage to write "
        r"it again$"
    )
    with pytest.raises(PipelineError, match=expect):
        sfm.run_sfm(
            video_frames / "images",
            tmp_path / "colmap",
            tmp_path / "und",
            default_settings()["sfm"],
            bad,
            progress=False,
            threads=1,
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames.json"]  # nothing written


def test_a_file_that_is_not_json_names_itself_and_the_stage_to_rerun(tmp_path):
    (tmp_path / "frames.json").write_text('{"stage": "extract_fr')
    with pytest.raises(
        PipelineError,
        match=r"^\[sfm\] cannot read .*frames\.json \(.*\): rerun the extract_frames "
        r"stage to write it again$",
    ):
        FramesRecord.read(tmp_path / "frames.json", "sfm")
    (tmp_path / "sfm.json").write_text("[1, 2]")
    with pytest.raises(
        PipelineError,
        match=r"^\[to_transforms\] .*sfm\.json is not a sfm\.json as sfm writes it: "
        r"it is not a JSON object\. .*rerun the sfm stage",
    ):
        SfmRecord.read(tmp_path / "sfm.json", "to_transforms")


def test_extract_frames_checks_its_record_before_writing_it(tmp_path, monkeypatch):
    # A bug in the writer (here: a focal-length note that is a number, not a sentence) stops the
    # stage before frames.json or the frames exist, rather than failing the next stage.
    write_orbit_photos(tmp_path / "photos", 4, 96, 64)
    monkeypatch.setattr(video, "focal_prior", lambda entries: (None, 42))
    with pytest.raises(
        PipelineError,
        match=r"^\[extract_frames\] extract_frames was about to write .*frames\.json "
        r"with 'focal_prior' of 'summary' is 42, not a string, which the stages "
        r"reading frames\.json would refuse: a bug in extract_frames; nothing was "
        r"written, please report it$",
    ):
        video.extract_frames(
            tmp_path / "photos",
            tmp_path / "images",
            tmp_path / "frames.json",
            frames_settings(min_frames=2),
            progress=False,
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos"]


def test_a_record_about_to_be_written_needs_every_code(photo_frames):
    obj = json.loads((photo_frames / "frames.json").read_text())
    del obj["frames"][0]["reason_code"]
    FramesRecord.from_json(obj, photo_frames / "frames.json", "report")  # read: derived
    with pytest.raises(PipelineError, match=r"about to write .*frame 0 has no 'reason_code'"):
        FramesRecord.from_json(obj, photo_frames / "frames.json", "extract_frames", writing=True)


# ----------------------------------------------------------------------------- sfm.json


def test_sfm_json_reads_with_or_without_its_codes(tmp_path):
    K = np.array([[50.0, 0, 32], [0, 50, 20], [0, 0, 1]])
    record = sfm_record(K, 64, 40, ["a.png", "b.png"], dropped=["c.png"])
    record["attempts"][0].update(
        camera_problem="its focal lengths disagree (fx 566 px, fy 48 px)", camera_problem_code="focal_lengths_disagree"
    )
    typed = SfmRecord.from_json(record, tmp_path / "sfm.json", "sfm", writing=True)
    assert typed.total == 3 and typed.dropped == ["c.png"] and typed.undistorted_camera["w"] == 64
    assert [(im.name, im.reason_code) for im in typed.images] == [
        ("a.png", None),
        ("b.png", None),
        ("c.png", "no_match"),
    ]
    old = copy.deepcopy(record)
    for key in ("change_code", "camera_problem_code"):
        del old["attempts"][0][key]
    del old["images"][2]["reason_code"]
    (tmp_path / "sfm.json").write_text(json.dumps(old))
    back = SfmRecord.read(tmp_path / "sfm.json", "report")
    assert (back.attempts[0].change_code, back.attempts[0].camera_problem_code) == (
        "as_configured",
        "focal_lengths_disagree",
    )
    assert back.images[2].reason_code == "no_match" and back.images[0].reason_code is None
    del old["matching"]["verified_pairs"]
    (tmp_path / "sfm.json").write_text(json.dumps(old))
    with pytest.raises(
        PipelineError,
        match=r"^\[report\] .*sfm\.json is not a sfm\.json as sfm writes it: "
        r"'matching' has no 'verified_pairs'\. .*rerun the sfm stage",
    ):
        SfmRecord.read(tmp_path / "sfm.json", "report")


def test_every_sentence_the_sfm_stage_writes_opens_as_its_code_says():
    # Frames left out of the model: each branch of the stage's own choice.
    for args, code in [
        ((10, 0, [5]), "few_features"),
        ((500, 0, [5]), "no_match"),
        ((500, 3, [5, 2]), "separate_model"),
        ((500, 3, [5]), "no_pose"),
    ]:
        got, sentence = sfm._why_not_registered(*args)
        assert got == code and code_of(sentence, IMAGE_REASONS) == code
    # Every change the ladder can make (climbed from two starts, as tests/test_sfm.py does).
    seen = set()
    for first, n, median in [
        (sfm.Attempt("as configured", 0, 4096, "sequential", 10, False, "OPENCV", "incremental"), 30, 500),
        (sfm.Attempt("as configured", -1, 4096, "sequential", 10, False, "OPENCV", "global"), 150, 4096),
    ]:
        steps, attempt = list(sfm.LADDER), first
        while attempt is not None:
            assert code_of(attempt.change, ATTEMPT_CHANGES) == attempt.change_code
            seen.add(attempt.change_code)
            last = sfm.Outcome(attempt, None, [], set(), {}, {"a": median}, {}, [], {}, None)
            attempt = sfm.next_attempt(attempt, steps, n, last)
    assert seen == set(ATTEMPT_CHANGES)
    # Cameras that cannot be right.
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV", 300.0, 320, 180)
    assert sfm.camera_check(cam) is None
    for params, code in [
        ([566.2, 48.5, 160.0, 90.0, 0, 0, 0, 0], "focal_lengths_disagree"),
        ([300.0, 310.0, 160.0, 90.0, -4.1, 103.5, 0, 0], "implausible_parameters"),
    ]:
        cam.params = params
        got, sentence = sfm.camera_check(cam)
        assert got == code and code_of(sentence, CAMERA_PROBLEMS) == code and sfm.camera_problem(cam) == sentence


def test_the_code_tables_are_what_the_module_says():
    # Longer openings first, so that code_of never stops at a shorter one that opens a longer.
    for table in (FRAME_REASONS, IMAGE_REASONS, ATTEMPT_CHANGES, CAMERA_PROBLEMS):
        openings = list(table.values())
        for i, a in enumerate(openings):
            assert not any(b.startswith(a) for b in openings[i + 1 :]), a
    assert set(records.FRAME_REASONS) == {"blurry", "sharpest", "sharper_in_window", "photo", "unreadable"}


def test_evaluate_writes_metrics_and_run_that_read_back_and_an_edited_one_is_refused(
    synthetic_dataset, tmp_path, tiny_settings
):
    import json

    from pipeline.evaluate import evaluate
    from pipeline.records import MetricsRecord, read_run
    from pipeline.train import train

    settings = tiny_settings("train.iterations=0", "evaluate.video_frames=0")
    train(synthetic_dataset, tmp_path / "train", settings, progress=False)
    evaluate(tmp_path / "train" / "model.pt", synthetic_dataset, tmp_path / "eval", settings, progress=False)
    path = tmp_path / "eval" / "metrics.json"
    record = MetricsRecord.read(path, "ablation_report")
    assert record.num_views == len(record.per_view) == 2 and record.model == "nerf"
    assert "coarse_samples" in record.extra  # the model's own sampling keys are kept
    assert read_run(tmp_path / "eval" / "run.json", "report")["model_spec"]["width"] > 0
    # An edited file: a key gone, a count that disagrees with the list.
    obj = json.loads(path.read_text())
    for broken, key in (
        ({k: v for k, v in obj.items() if k != "psnr"}, "'psnr'"),
        ({**obj, "num_views": 3}, "num_views"),
    ):
        path.write_text(json.dumps(broken))
        with pytest.raises(PipelineError, match=rf"{key}.*rerun the evaluate stage"):
            MetricsRecord.read(path, "ablation_report")


def test_render_video_writes_a_video_record_that_reads_back_and_an_edited_one_is_refused(
    synthetic_dataset, tmp_path, tiny_settings
):
    from pipeline.records import read_video
    from pipeline.render_video import render_video
    from pipeline.train import train

    settings = tiny_settings("train.iterations=0", "evaluate.video_frames=2")
    train(synthetic_dataset, tmp_path / "train", settings, progress=False)
    written = render_video(
        tmp_path / "train" / "model.pt", synthetic_dataset, tmp_path / "video", settings, progress=False
    )
    path = tmp_path / "video" / "video.json"
    assert read_video(path, "scene_report") == written and written["frames"] == 2 and written["size"] == [16, 16]
    for broken, key in (
        ({k: v for k, v in written.items() if k != "frames"}, "'frames'"),
        ({**written, "fps": "x"}, "'fps'"),
    ):
        path.write_text(json.dumps(broken))
        with pytest.raises(PipelineError, match=rf"{key}.*rerun the render_video stage"):
            read_video(path, "scene_report")
