# Every tunable of the workflow. Snakemake validates this file (and any --config override)
# against workflow/schemas/config.schema.yaml before a job runs; `python -m pipeline <stage>`
# reads the same file, so both ways of running use one set of defaults.
# Per-scene overrides go under `scenes:`, e.g.  scenes: {lego: {train: {iterations: 500}}}

# --- Lego (NeRF-synthetic) source for rule prepare_lego --------------------------------
# A folder, a .zip/.tar(.gz) archive or an http(s) URL. Offline, point it at a local copy:
#   snakemake results/lego --config lego_source=../shared/data/nerf_synthetic/lego
lego_source: http://cseweb.ucsd.edu/~viscomp/projects/LF/papers/ECCV20/nerf/nerf_example_data.zip
lego_sha256: null        # expected SHA-256 of an archive or URL source (null: not checked)
resolution: 400          # side of the prepared Lego images (800 = official; 400 = "half_res")

# --- shared by training and evaluation --------------------------------------------------
seed: 0
device: auto             # auto (CUDA when present) | cpu | cuda
model: nerf              # nerf: the classic MLP of the seed
downscale: 4             # load images at 1/downscale of their stored size (train and evaluate)
background: white        # white: composite RGBA onto white and render onto white | black
near: 2.0                # ray range when the dataset JSON carries no near/far (Blender scenes: 2, 6)
far: 6.0

train:
  iterations: 2000
  batch_rays: 1024       # rays per step, drawn at random across all training images
  lr: 5.0e-4             # Adam learning rate at step 0 ...
  lr_final: 5.0e-5       # ... decayed exponentially to this at the last step
  samples: 64            # stratified samples per ray
  checkpoint_every: 250  # steps between resumable checkpoints
  log_every: 25          # steps between rows of train_log.csv
  time_budget_s: null    # stop early after this many seconds of training (null: no limit)

# The classic NeRF of the seed (model: nerf).
nerf:
  depth: 8
  width: 256
  skip: 4                # re-concatenate the encoded input after this many layers
  pe_freqs: 10           # L of the positional encoding of positions
  include_input: true    # concatenate x to its encoding

evaluate:
  every: 8               # evaluate every k-th test view (1: all 200 Lego views)
  chunk: 4096            # rays per forward pass when rendering
  samples: 64            # samples per ray when rendering (deterministic bin midpoints)
  ssim: true             # SSIM with the mip-NeRF settings (11×11 Gaussian, sigma 1.5)
  video_frames: 40       # frames of the orbit video of novel views
  video_fps: 20
  video_elevation_deg: 30

# --- captures: video or photos -> frames -> COLMAP -> Lego-style dataset -------------------
# Rules extract_frames, sfm, to_transforms (workflow/rules/capture.smk) for data/<scene>/video.mp4
# (.mov, .m4v, any case) or data/<scene>/photos/.
frames:
  target: 150            # frames kept from a video: one per equal time window (all, if the clip has fewer)
  max_side: 960          # longer side of the written frames in px (area downscaling; never enlarged)
  blur_ratio: 0.35       # drop a window whose sharpest frame is below this x its neighbours' median sharpness (0: keep all)
  blur_neighbours: 2     # windows on each side that the blur test compares with
  min_frames: 20         # fewer usable frames (or photos) than this is an error

sfm:
  camera_model: OPENCV   # COLMAP model of the one camera all frames share: SIMPLE_PINHOLE | PINHOLE | SIMPLE_RADIAL | RADIAL | OPENCV | FULL_OPENCV
  matcher: auto          # auto: sequential for video frames, exhaustive for photos | sequential | exhaustive
  sequential_overlap: 10 # sequential: each frame is matched with this many following frames ...
  quadratic_overlap: false # ... and, if true, with those 2, 4, 8, ... frames ahead as well
  loop_detection: true   # sequential: also match the earlier frames a path returns to (closes an orbit)
  vocab_tree_path: null  # COLMAP vocabulary tree for loop detection; null: build a small one from the capture (offline)
  mapper: incremental    # incremental (COLMAP) | global (GLOMAP, merged into COLMAP 4)
  max_num_features: 4096 # SIFT features kept per image
  first_octave: 0        # SIFT first octave; -1 (COLMAP's default) doubles images first: more small features, ~3x slower on CPU
  min_registered_ratio: 0.5  # fail below this fraction of frames registered; above it, go on without the others
  seed: 0                # random seed of COLMAP (mapping is then repeatable)
  verbose: false         # show COLMAP's own log lines

transforms:
  test_every: 8          # every k-th registered frame (name order, from the first) is a test view; val = the test views
  center: focus          # focus: the point nearest all optical axes (object-centric captures; falls back to poses if ill-posed) | poses: mean camera position
  radius: 4.0            # after scaling, the cameras' mean distance from the centre (the Lego cameras sit at ~4)
  depth_percentiles: [1.0, 99.0]  # near/far from these percentiles of the sparse points' depths in the cameras ...
  depth_padding: 0.2     # ... widened: near x (1 - p), far x (1 + p)
  aabb_percentiles: [1.0, 99.0]   # aabb from these per-axis percentiles of the normalised sparse points ...
  aabb_padding: 0.1      # ... grown by this fraction of its size on every side

# The synthetic demo scene (rule demo_video -> data/demo/video.mp4 + ground_truth.json), a
# textured still life on a disc filmed along one orbit; `snakemake results/demo` runs it all.
demo:
  frames: 96             # video frames, evenly spaced along one full orbit
  width: 640             # video size in px (even numbers)
  height: 360
  fps: 24
  fov_x_deg: 50.0        # horizontal field of view
  radius: 4.0            # orbit radius around the look-at point (world units)
  elevation_deg: 25.0    # camera elevation above the disc ...
  wobble_deg: 5.0        # ... varying by this much, twice per orbit, like a hand-held capture
  crf: 18                # libx264 constant quality (lower: better, larger)
  seed: 0                # texture seed

scenes: {}
