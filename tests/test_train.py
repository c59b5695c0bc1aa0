import csv
import json
import signal
import subprocess
import sys
import time

import pytest
import torch

from pipeline import PipelineError
from pipeline.checkpoint import load_state
from pipeline.config import STAGE_KEYS
from pipeline.train import learning_rate, train, training_progress
from tests.conftest import TINY, TINY_TENSORF, scene_results


def read_log(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_training_fits_and_writes_model_log_and_checkpoint(synthetic_dataset, tmp_path, tiny_settings):
    settings = tiny_settings("train.iterations=60", "train.log_every=10", "train.checkpoint_every=30")
    summary = train(synthetic_dataset, tmp_path / "run", settings, progress=False)
    assert summary["iterations"] == 60
    rows = read_log(tmp_path / "run" / "train_log.csv")
    assert [int(r["iteration"]) for r in rows] == [10, 20, 30, 40, 50, 60]
    assert all(float(r["seconds"]) > 0 for r in rows)
    assert float(rows[-1]["loss"]) < float(rows[0]["loss"])
    state = load_state(tmp_path / "run" / "model.pt")
    assert state["model_name"] == "nerf" and state["step"] == 60 and "optimizer" not in state


def test_learning_rate_decays_exponentially_by_steps_or_by_time_budget():
    assert learning_rate(training_progress(0, 100, 0.0, None), 1e-3, 1e-5) == pytest.approx(1e-3)
    assert learning_rate(training_progress(50, 100, 99.0, None), 1e-3, 1e-5) == pytest.approx(1e-4)
    assert learning_rate(training_progress(100, 100, 0.0, None), 1e-3, 1e-5) == pytest.approx(1e-5)
    # a run that its time budget will end at 10 s is halfway at 5 s, whatever its step count
    assert training_progress(10, 1000, 5.0, 10.0) == pytest.approx(0.5)
    assert training_progress(900, 1000, 5.0, 10.0) == pytest.approx(0.9)


@pytest.mark.parametrize(
    "model, overrides, start, final",
    [
        # the classic NeRF: train.lr -> train.lr_final (TINY: 0.005 -> 0.001)
        ("nerf", [], 0.005, 0.001),
        # the fast model: its grids' own rate, decayed to tensorf.lr_decay of it; train.lr_final is not its
        ("tensorf", TINY_TENSORF + ["tensorf.grid_lr=0.04", "tensorf.lr_decay=0.5"], 0.04, 0.02),
    ],
)
def test_each_model_decays_its_own_learning_rate(
    synthetic_dataset, tmp_path, tiny_settings, model, overrides, start, final
):
    settings = tiny_settings(*overrides, "train.iterations=20", "train.log_every=10")
    train(synthetic_dataset, tmp_path / "run", settings, progress=False)
    rows = read_log(tmp_path / "run" / "train_log.csv")
    # the rate of step 19 (the row of iteration 20), progress 19/20 of the way from start to final
    assert float(rows[-1]["lr"]) == pytest.approx(start * (final / start) ** (19 / 20), rel=1e-6)


def test_a_killed_run_resumes_from_its_last_checkpoint(synthetic_dataset, tmp_path, subprocess_env):
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "pipeline",
        "train",
        "--data",
        str(synthetic_dataset),
        "--out",
        str(out),
        "--no-progress",
    ] + [
        a
        for s in TINY + ["train.iterations=600", "train.checkpoint_every=50", "train.log_every=50"]
        for a in ("--set", s)
    ]
    # 600 steps: long enough that the kill lands mid-run (0.5 s after the first checkpoint), short
    # enough that the resumed part ends well inside its timeout on a loaded 2-core machine.
    proc = subprocess.Popen(cmd, env=subprocess_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    ckpt = out / "checkpoints" / "last.pt"
    deadline = time.time() + 120
    while not ckpt.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert ckpt.exists() and not (out / "model.pt").exists()
    killed_at = load_state(ckpt)["step"]
    assert 0 < killed_at < 600
    rerun = subprocess.run(cmd, env=subprocess_env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert f"resuming from {ckpt} at iteration {killed_at}" in rerun.stdout
    assert "600 iterations" in rerun.stdout and f"(resumed from iteration {killed_at})" in rerun.stdout
    iters = [int(r["iteration"]) for r in read_log(out / "train_log.csv")]
    assert iters == list(range(50, 601, 50))  # one continuous log, no restart, no duplicates
    assert load_state(out / "model.pt")["step"] == 600


def interrupt_at_step_20(dataset, out, settings) -> None:
    """Train until an interrupt at step 20 (checkpoints every 10 steps leave one at 10 or 20)."""

    def crash(step, seconds, model):
        if step == 20:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(dataset, out, settings, progress=False, on_log=crash)


def test_other_settings_start_over(synthetic_dataset, tmp_path, tiny_settings, capsys):
    settings = tiny_settings("train.iterations=40", "train.checkpoint_every=10", "train.log_every=10")
    interrupt_at_step_20(synthetic_dataset, tmp_path / "run", settings)
    assert load_state(tmp_path / "run" / "checkpoints" / "last.pt")["step"] == 10
    train(synthetic_dataset, tmp_path / "run", tiny_settings("train.iterations=40", "train.lr=0.002"), progress=False)
    assert "starting over" in capsys.readouterr().out


def test_the_result_stages_write_scores_renders_a_video_and_the_scene_folder(
    synthetic_dataset, tmp_path, tiny_settings
):
    import imageio.v3 as iio

    settings = tiny_settings("train.iterations=30")
    train(synthetic_dataset, tmp_path / "run", settings, progress=False)
    metrics = scene_results(
        tmp_path / "run" / "model.pt",
        synthetic_dataset,
        tmp_path,
        settings,
        "res",
        train_log=tmp_path / "run" / "train_log.csv",
    )
    # evaluate: the scores and renders, no video (render_video's)
    assert sorted(p.name for p in (tmp_path / "eval").iterdir()) == ["depth", "metrics.json", "renders", "run.json"]
    assert sorted(p.name for p in (tmp_path / "video").iterdir()) == ["video.json", "video.mp4"]
    saved = json.loads((tmp_path / "res" / "metrics.json").read_text())
    assert saved == metrics == json.loads((tmp_path / "eval" / "metrics.json").read_text())
    for key in ("psnr", "ssim", "num_views", "views", "per_view", "train_seconds", "iterations"):
        assert key in saved
    assert saved["num_views"] == 2 and saved["views"] == ["r_0", "r_1"] and saved["iterations"] == 30
    assert saved["samples_per_ray"] == settings["evaluate"]["samples"]
    assert all(torch.isfinite(torch.tensor(v["psnr"])) for v in saved["per_view"])
    side = iio.imread(tmp_path / "res" / "renders" / "r_0.png")
    assert side.shape == (16, 32, 3)  # prediction | ground truth
    assert iio.imread(tmp_path / "res" / "depth" / "r_1.png").shape == (16, 16, 3)
    assert iio.imread(tmp_path / "res" / "video.mp4").shape[0] == 2
    video = json.loads((tmp_path / "res" / "video.json").read_text())
    assert video["frames"] == 2 and video["path"] == "orbit" and video["size"] == [16, 16]
    assert (tmp_path / "res" / "train_log.csv").exists() and (tmp_path / "res" / "report.html").exists()
    # the stages' files are linked into the scene folder, not stored twice
    assert (tmp_path / "res" / "renders" / "r_0.png").samefile(tmp_path / "eval" / "renders" / "r_0.png")
    assert (tmp_path / "res" / "video.mp4").samefile(tmp_path / "video" / "video.mp4")
    run = json.loads((tmp_path / "res" / "run.json").read_text())
    assert run["train_settings"]["train"]["iterations"] == 30
    # what evaluate read, not the defaults of what it did not (train.*: the training's, above)
    assert run["evaluate_settings"] == {key: settings[key] for key in STAGE_KEYS["evaluate"]}
    assert "train" not in run["evaluate_settings"]
    for lib in ("pipeline", "torch", "pycolmap", "opencv", "numpy"):
        assert run["versions"][lib]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folders left


def test_no_video_frames_write_a_video_record_saying_so_and_a_page_without_one(
    synthetic_dataset, tmp_path, tiny_settings
):
    settings = tiny_settings("train.iterations=2", "evaluate.video_frames=0")
    train(synthetic_dataset, tmp_path / "run", settings, progress=False)
    scene_results(tmp_path / "run" / "model.pt", synthetic_dataset, tmp_path, settings, "res")
    assert sorted(p.name for p in (tmp_path / "video").iterdir()) == ["video.json"]
    assert json.loads((tmp_path / "video" / "video.json").read_text())["frames"] == 0
    assert "No video was rendered" in (tmp_path / "res" / "report.html").read_text()


def test_missing_dataset_is_a_clear_error(tmp_path, tiny_settings):
    with pytest.raises(PipelineError, match="transforms_train.json does not exist"):
        train(tmp_path / "nowhere", tmp_path / "run", tiny_settings(), progress=False)


def test_a_finished_run_leaves_no_resumable_state(synthetic_dataset, tmp_path, tiny_settings):
    settings = tiny_settings("train.iterations=20", "train.checkpoint_every=5")
    train(synthetic_dataset, tmp_path / "run", settings, progress=False)
    assert not (tmp_path / "run" / "checkpoints" / "last.pt").exists()
    assert (tmp_path / "run" / "model.pt").exists()


def test_resuming_under_another_thread_count_says_so(synthetic_dataset, tmp_path, tiny_settings, capsys):
    # The thread count changes the last bits of CPU sums, so the resumed part would not repeat an
    # uninterrupted run exactly: the rerun says so (and still resumes).
    settings = tiny_settings("train.iterations=30", "train.checkpoint_every=10", "train.log_every=10")
    interrupt_at_step_20(synthetic_dataset, tmp_path / "run", settings)
    threads = torch.get_num_threads()
    other = 1 if threads != 1 else 2
    capsys.readouterr()
    torch.set_num_threads(other)
    try:
        summary = train(synthetic_dataset, tmp_path / "run", settings, progress=False)
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    assert summary["resumed_from"] == 10
    assert f"resuming under another runtime (threads {threads} -> {other})" in out
    assert load_state(tmp_path / "run" / "model.pt")["runtime"]["threads"] == other


def test_depth_rays_pass_through_their_sparse_points_and_see_their_pixel():
    # A split with known cameras and 3D points: each sparse-depth ray, followed for the point's
    # depth, ends on the point, and its target is the pixel the point falls in.
    from pipeline import synthetic
    from pipeline.cameras import project
    from pipeline.dataset import Split
    from pipeline.train import RaySampler

    c2w = synthetic.orbit_cameras(2)
    K = synthetic.intrinsics_for(32, 24, 50.0)
    points = torch.tensor([[0.3, -0.2, 0.4], [-0.5, 0.1, 0.2], [0.0, 0.0, 0.0]], dtype=torch.float64)
    rows = []
    for i in range(2):
        uv = project(points.numpy(), c2w[i], K)
        depth = -(points.numpy() - c2w[i][:3, 3]) @ c2w[i][:3, 2]
        rows += [[i, u, v, d] for (u, v), d in zip(uv, depth)]
    images = torch.rand(2, 24, 32, 3)
    split = Split(
        images=images,
        c2w=torch.tensor(c2w, dtype=torch.float32),
        K=torch.tensor(K, dtype=torch.float32).expand(2, 3, 3),
        names=["a", "b"],
        near=1.0,
        far=8.0,
        aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]),
        unbounded=True,
        depth_points=torch.tensor(rows, dtype=torch.float32),
    )
    torch.manual_seed(0)
    sampler = RaySampler(split, torch.device("cpu"))
    origins, dirs, target, depth = sampler.sample_depth(64)
    ends = origins + depth[:, None] * dirs
    assert (ends[:, None] - points.float()[None]).norm(dim=2).min(dim=1).values.max() < 1e-3  # float32
    img = sampler.last_image
    hit = split.depth_points[:, 1:3]
    for k in range(8):
        match = torch.nonzero((split.depth_points[:, 3] == depth[k]) & (split.depth_points[:, 0] == img[k]))[0, 0]
        u, v = hit[match].long().tolist()
        assert torch.equal(target[k], images[img[k], v, u])


def test_batch_rays_auto_halves_the_batch_of_an_unbounded_scene():
    from pipeline.train import AUTO_BATCH_RAYS, batch_size

    assert batch_size("auto", False) == AUTO_BATCH_RAYS[False] == 4096  # Lego: what its figures were measured with
    assert batch_size("auto", True) == AUTO_BATCH_RAYS[True] == 2048  # a capture
    assert batch_size(1024, True) == batch_size(1024, False) == 1024
