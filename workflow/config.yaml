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
model: tensorf           # tensorf: the fast grid model (default) | nerf: the classic MLP of the seed
downscale: 1             # load images at 1/downscale of their stored size (train and evaluate)
background: white        # white: composite RGBA onto white and render onto white | black
near: 2.0                # ray range when the dataset JSON carries no near/far (Blender scenes: 2, 6)
far: 6.0

# Training ends after a fixed number of steps, so the same commit, data, seed and thread count
# give the same model on any machine, however busy. Each model has its own step count
# (tensorf.iterations, nerf.iterations); train.iterations overrides it for whichever model runs.
# For model: nerf on a CPU use e.g. downscale: 4, train: {batch_rays: 1024}.
train:
  iterations: null       # null: the model's own step count (tensorf.iterations or nerf.iterations)
  batch_rays: auto       # rays per step, drawn at random across all training images; auto: 4096, or 2048 for
                         # an unbounded scene (a capture; see pipeline/train.py AUTO_BATCH_RAYS)
  lr: 5.0e-4             # the classic NeRF's Adam rate at step 0 ... (the fast model's: tensorf.grid_lr, network_lr,
  lr_final: 5.0e-5       # ... decayed exponentially to this at the last step      lr_decay)
  samples: 64            # stratified samples per ray
  depth_weight: 0.1      # captures: weight of the sparse-depth loss on rays through the SfM points (0: off);
                         # without it 21 views of a room fit their images with fog just in front of each camera
  depth_rays: 512        # ... rays through random SfM points added to each step's batch
  depth_margin: 0.1      # ... weight closer than (1 - this) x the point's depth counts as fog
  checkpoint_every: 250  # steps between resumable checkpoints
  log_every: 25          # steps between rows of train_log.csv
  time_budget_s: null    # opt-in cap: also stop after this many seconds. NOT reproducible: how far a run gets
                         # (and its lr schedule, which then follows the clock) depends on the machine's speed and load

# The classic NeRF of the seed (model: nerf).
nerf:
  iterations: 20000      # training steps (train.iterations overrides); ~9 h at 1,024 rays x 64 samples on 2 CPU cores
  depth: 8
  width: 256
  skip: 4                # re-concatenate the encoded input after this many layers
  pe_freqs: 10           # L of the positional encoding of positions
  include_input: true    # concatenate x to its encoding
  view_dependence: false # colour branch also takes the encoded viewing direction
  dir_freqs: 4           # L of the direction encoding (with view_dependence)
  fine_samples: 0        # > 0: hierarchical sampling, a fine network at this many extra samples
  activation: relu       # relu (with positional encoding) | siren | garf (use with pe_freqs: 0)
  siren_w0: 30.0         # SIREN's frequency factor omega_0
  garf_sigma: 0.1        # GARF's Gaussian width
  # Occupancy (as the fast model): even steps through the scene box instead of train/evaluate.samples stratified
  # samples from near to far; a mask skips empty space and rays stop once opaque, so the MLP runs with gradients
  # only on samples that can matter. Bounded scenes only; not with fine_samples > 0.
  occupancy: false       # true: march the occupancy estimator (pipeline/occupancy.py); false: the seed's sampling
  occupancy_aabb: null   # box the rays are clipped to and the mask covers, [[x, y, z] min, [x, y, z] max];
                         # null: the scene box
  occupancy_resolution: 64 # mask points per axis (all occupied until the first update)
  occupancy_step: 0.01   # march step, a fraction of the box diagonal (Lego's 3^3 box: 0.052 world units, ~1 mask cell)
  occupancy_steps: [50, 100, 200, 400, 700]  # iterations after which the mask is rebuilt from the field's density ...
  occupancy_every: 1000  # ... and also every this many iterations (0: only at occupancy_steps)
  occupancy_threshold: 1.0e-2 # a mask point is occupied if its alpha over one step exceeds min(this, mean alpha),
                         # then dilated by one point
  occupancy_early_stop: 1.0e-3 # stop a ray once its transmittance is below this

# The fast model (model: tensorf): TensoRF vector-matrix grids + occupancy mask + a small MLP
# (pipeline/models/tensorf.py). Samples per ray follow from step_ratio and the grid, not from
# train.samples / evaluate.samples. Steps below count iterations from 1.
tensorf:
  iterations: 3000       # training steps (train.iterations overrides); Lego: 3,000 took 532 s on 2 CPU cores (2026-12-21), 760 s before the compiled training loops
  init_voxels: 32768     # grid points at the start (32^3), spread over the scene box by its aspect
  final_voxels: 8000000  # ... grown log-evenly to this (200^3) at the upsample_steps
  upsample_steps: [100, 200, 350, 500, 700]  # iterations after which the grids are resampled finer
  mask_steps: [40, 100, 200, 400, 700, 1200]  # iterations after which the occupancy mask is rebuilt
  shrink: true           # at each mask update, crop box and grids to the occupied region
  density_rank: 16       # components per plane/line pair of the density grid
  app_rank: 16           # components per plane/line pair of the appearance grid
  app_dim: 27            # appearance features after the linear basis (input of the MLP)
  feat_pe: 0             # positional-encoding octaves of the appearance features (0: the features as they are)
  view_pe: 2             # positional-encoding octaves of the view direction
  mlp_width: 64          # width of the two hidden layers of the colour MLP
  decoder: mlp           # colour from features: mlp (TensoRF's MLP_Fea) | sh (9 SH coefficients per channel, app_dim 27, no network)
  density_shift: -10.0   # sigma = softplus(feature + shift) * scale: starts nearly empty ...
  density_scale: 25.0    # ... and reaches opaque within a few voxels once features grow
  step_ratio: 1.0        # sample spacing in voxel sides of the current grid
  early_stop: 1.0e-3     # stop a ray once its transmittance is below this
  weight_threshold: 1.0e-3 # training colours only samples whose compositing weight exceeds this (a render: never below 1e-3)
  faint_steps: auto      # ... except in the first steps, which colour down to 1e-5: a scene that starts black must colour its faint
                         # first samples to learn; auto: 100 when unbounded, else 0 (a bounded scene starts on its background)
  mask_threshold: 1.0e-2 # a grid point is occupied if its alpha over one step exceeds min(this, mean alpha); then dilated by 1
  grid_lr: 0.03          # Adam rate of the grids at step 0 ...
  network_lr: 2.0e-3     # ... and of the basis, MLP and appearance codes; both decay exponentially ...
  lr_decay: 0.2          # ... to this fraction of their start at the last step. TensoRF's 0.02 / 1e-3 / 0.1 are tuned for
                         # 30,000 steps; at 3,000 these gave Lego 33.02 dB over 200 views against 31.89 (README, Lego)
  l1_weight: 8.0e-5      # L1 sparsity weight on the density factors before the first mask ...
  l1_weight_masked: 4.0e-5  # ... and after it
  march_block: 32        # samples per ray marched at once in the gradient-free pass (fewer: less work past a ray's end, more steps)
  unbounded: auto        # auto: from the dataset (captures: true; Lego, RGBA: false) | true: all of space by scene contraction (pipeline/contraction.py) | false: the scene box only, background colour beyond
  appearance_dim: auto   # per-training-image appearance code size (exposure, white balance); auto: 8 when unbounded, else 0 | an integer (0: none)
  distortion_weight: auto  # Mip-NeRF 360's distortion loss (against floaters and fog along rays); auto: 0.01 when unbounded, else 0 | a number
  tv_weight: auto        # total variation of the grids' planes (smooth geometry and colour from few views); auto: 1.0 when unbounded, else 0 | a number.
                         # Off (0) at 3,000 steps: kitchen 17.82 dB (on: 17.89), demo 21.05 dB (on: 21.42), ~5 % faster steps
  random_background: auto # training composites what a ray does not absorb onto a random colour (a render: its mean, grey), so light
                         # passing through the whole field is an error; auto: true when unbounded (every pixel of a capture shows
                         # something; without it the colosseum trained a translucent fog), false otherwise | true | false

evaluate:
  every: 1               # evaluate every k-th test view (1: all 200 Lego views)
  chunk: 8192            # rays per forward pass when rendering (two at a time on 2 cores; Lego: 4,096 took 5-15 % longer a view)
  samples: 64            # samples per ray when rendering (deterministic bin midpoints)
  ssim: true             # SSIM with the mip-NeRF settings (11×11 Gaussian, sigma 1.5)
  video_frames: 40       # frames of the video of novel views (0: no video)
  video_fps: 20
  video_scale: auto      # video size relative to the scored views; auto: the stored frames' size (undoes downscale: the demo,
                         # scored at 320×180, gets a 640×360 video) | a number (0.5: half size, a quarter of the render time)
  video_elevation_deg: 30  # orbit: camera elevation above the scene's horizontal plane
  path: auto             # camera path of the video: orbit | capture (a smooth path through the registered cameras) | a nerfstudio camera_path.json; auto: capture for captures, orbit for Lego

# Rule export (`snakemake results/export/<scene>`): a trained field as files other tools open.
export:
  resolution: 256        # marching-cubes steps along the scene box's longest side
  density_threshold: auto  # density (per world unit) of the surface; auto: ln 2 / step, where one grid step turns half opaque
  point_stride: 4        # dense point cloud: every 4th pixel of each training view, in both directions ...
  min_opacity: 0.95      # ... where the rendered opacity reaches this

# --- captures: video or photos -> frames -> COLMAP -> Lego-style dataset -------------------
# Rules extract_frames, sfm, to_transforms (workflow/rules/capture.smk) for data/<scene>/video.mp4
# (.mov, .m4v, any case) or data/<scene>/photos/.
frames:
  target: 150            # frames kept from a video: one per equal time window (all, if the clip has fewer)
  max_side: 960          # longer side of the written frames in px (area downscaling; never enlarged)
  blur_ratio: 0.35       # drop a window whose sharpest frame is below this x its neighbours' median sharpness (0: keep all)
  blur_neighbours: 2     # windows on each side that the blur test compares with
  min_frames: auto       # fewer usable frames (or photos) than this is an error; auto: 8, what the later stages need (every 8th frame a test view, 7 or more to train on)

sfm:
  camera_model: auto     # COLMAP model of the one camera all frames share: auto | SIMPLE_PINHOLE | PINHOLE | SIMPLE_RADIAL | RADIAL | OPENCV | FULL_OPENCV;
                         # auto: OPENCV up to 100 frames (its two focal lengths drifting apart flag a wrong model, and the ladder's
                         # next step is SIMPLE_RADIAL), SIMPLE_RADIAL (COLMAP's default) for longer videos (see pipeline/sfm.py)
  matcher: auto          # auto: exhaustive for photos and videos of <= 35 frames (bench/bench_matching.py), sequential + loop detection for longer videos | sequential | exhaustive
  sequential_overlap: 10 # sequential: each frame is matched with this many following frames ...
  quadratic_overlap: true # ... and, if true, with those 2, 4, 8, ... frames ahead as well (COLMAP's default: wide-baseline pairs to start a model from)
  loop_detection: true   # sequential: also match the earlier frames a path returns to (closes an orbit)
  vocab_tree_path: null  # COLMAP vocabulary tree for loop detection; null: build a small one from the capture (offline)
  mapper: auto           # auto: incremental (COLMAP) up to 100 frames, global (GLOMAP, merged into COLMAP 4) beyond | incremental | global
  max_num_features: 2048 # SIFT features kept per image (whole scale levels: upsampled frames keep up to ~2x); matching costs ~its square per pair
  first_octave: auto     # SIFT first octave; -1 (COLMAP's default) doubles images first: more small features, ~3x slower on CPU; auto: -1 when 8 probed frames give < 1,250 median features at 0
  attempts: 6            # at most this many tries (1: the configured settings only); each adds one change: SIMPLE_RADIAL camera, relaxed initial pair, more pairs, upsampled/more SIFT, global mapper
  good_ratio: auto       # stop trying once a model registers this fraction of the frames with a plausible camera; else the best attempt is kept;
                         # auto: 1 (every frame) for captures of <= 35 frames (photos: each covers views the others miss), 0.95 for longer videos
  min_registered_ratio: 0.5  # fail below this fraction of frames registered (by the best attempt); above it, go on without the others
  threads: -1            # COLMAP's CPU threads (-1: all the rule is given); 1: repeatable poses (sfm.json says "repeatable")
  seed: 0                # random seed of COLMAP (with threads: 1, mapping is then repeatable)
  verbose: false         # show COLMAP's own log lines

transforms:
  test_every: 8          # every k-th frame (name order, from the first, counted over all frames: registered or not) is a test view if it registered; val = the test views
  center: focus          # focus: the point nearest all optical axes (object-centric captures; falls back to poses if ill-posed) | poses: mean camera position
  radius: 4.0            # after scaling, the cameras' mean distance from the centre (the Lego cameras sit at ~4)
  depth_percentiles: [1.0, 99.0]  # near/far from these percentiles of the sparse points' depths in the cameras ...
  depth_padding: 0.2     # ... widened: near x (1 - p), far x (1 + p)
  aabb_percentiles: [1.0, 99.0]   # aabb from these per-axis percentiles of the normalised sparse points ...
  aabb_padding: 0.1      # ... grown by this fraction of its size on every side

# The synthetic demo scene (rule demo_video -> data/demo/video.mp4 + ground_truth.json): a
# textured still life on a table inside a textured room, filmed like a phone video: one
# hand-held orbit at eye level, mild lens distortion, drifting exposure and white balance.
# `snakemake results/demo` runs it all.
demo:
  frames: 96             # video frames, evenly spaced along one full orbit
  width: 640             # video size in px (even numbers)
  height: 360
  fps: 24
  fov_x_deg: 50.0        # horizontal field of view
  radius: 4.0            # orbit radius around the look-at point (world units)
  elevation_deg: 25.0    # camera elevation above the table ...
  wobble_deg: 5.0        # ... varying by this much, twice per orbit
  shake: 0.05            # hand shake: camera position and aim off by up to this x radius, smoothly
  roll_deg: 2.0          # ... and the camera rolled by up to this
  room: true             # the table stands in a room (false: white beyond the table, a bounded scene)
  k1: -0.05              # radial lens distortion (OpenCV / COLMAP OPENCV k1, k2): mild barrel
  k2: 0.0
  exposure_stops: 0.3    # auto exposure: brightness drifts by up to this many stops over the clip
  white_balance: 0.05    # auto white balance: red against blue drifts by up to this fraction
  crf: 18                # libx264 constant quality (lower: better, larger)
  seed: 0                # texture and hand-shake seed

# --- the seed's experiments ---------------------------------------------------------------
# 2D image fitting: `snakemake results/image2d/<name>` fits every variant to the image
# data/image2d/<name>.png|jpg, or to scikit-image's sample image <name> (astronaut, coffee, ...).
image2d:
  size: 256              # the target is centre-cropped square and resized to size × size
  iterations: 10000
  batch: 1024            # random pixels per step (the score is always on the whole image); 1,024 so the five
                         # fits take ~12 core-minutes (2,048: ~25, over the target's 10-minute goal on 2 cores)
  log_every: 500         # steps between whole-image scores in log.csv (each costs ~10-20 steps' time)
  defaults:              # every variant starts from these (the seed's baseline model) ...
    pe_freqs: 6          # L of the positional encoding (0: raw coordinates)
    include_input: true
    hidden: 1            # hidden layers between the input and the output layer
    width: 256
    activation: relu     # relu | siren | garf
    siren_w0: 30.0
    garf_sigma: 0.1
    lr: 1.0e-3           # Adam, decayed exponentially to lr_final
    lr_final: 1.0e-3
  variants:              # ... and override what they change
    baseline: {}
    no_encoding: {pe_freqs: 0}
    improved: {pe_freqs: 10, hidden: 2, width: 256, lr: 2.0e-3, lr_final: 1.0e-4}
    siren: {pe_freqs: 0, activation: siren, hidden: 3, lr: 1.0e-4, lr_final: 1.0e-5}
    garf: {pe_freqs: 0, activation: garf, hidden: 3, lr: 1.0e-3, lr_final: 1.0e-4}

# NeRF ablation: `snakemake results/ablation/<scene>` trains each variant (settings merged
# over the scene's) for the same number of steps at a reduced resolution, then tabulates
# PSNR, SSIM, steps, training seconds and render time: the same steps on any machine, the
# seconds show what each variant costs.
ablation:
  iterations: 1000       # training steps of every variant (a variant may set its own train.iterations)
  time_budget_s: null    # opt-in cap in training seconds per variant. NOT reproducible: where a run stops depends on the machine and its load
  downscale: 8           # Lego 400 -> 50×50
  evaluate_every: 8      # every 8th test view
  # The classic variants draw 256 rays × 32 samples per step: at ~30 µs per sample (forward +
  # backward, 2 cores) that is ~4 steps a second, ~4 minutes for the 1,000 steps (hierarchical
  # sampling ~2.4× that); the seed's 1024 × 64 would be ~8× the time per step.
  variants:
    baseline: {model: nerf, train: {batch_rays: 256, samples: 32}, evaluate: {samples: 32}}
    view_dependence: {model: nerf, train: {batch_rays: 256, samples: 32}, evaluate: {samples: 32}, nerf: {view_dependence: true}}
    hierarchical: {model: nerf, train: {batch_rays: 256, samples: 32}, evaluate: {samples: 32}, nerf: {fine_samples: 32}}
    siren: {model: nerf, train: {batch_rays: 256, samples: 32, lr: 2.0e-4, lr_final: 2.0e-5}, evaluate: {samples: 32}, nerf: {activation: siren, pe_freqs: 0}}
    garf: {model: nerf, train: {batch_rays: 256, samples: 32}, evaluate: {samples: 32}, nerf: {activation: garf, pe_freqs: 0}}
    occupancy: {model: nerf, train: {batch_rays: 256, samples: 32}, evaluate: {samples: 32}, nerf: {occupancy: true}}
    fast: {model: tensorf}

# Per-scene overrides. The demo capture (84 training views of 640×360, a room around the table)
# trains at half size (320×180) with 1,024 rays a step (+ 256 through SfM points) and renders a
# shorter video, so `snakemake` on the embedded default ends well within 15 minutes (its 3,000
# steps: ~6 minutes of training; 2,048 + 512 rays for 2,000 steps scored the same 21.9 dB).
scenes:
  demo:
    downscale: 2
    train: {batch_rays: 1024, depth_rays: 256}
    evaluate: {video_frames: 24}
