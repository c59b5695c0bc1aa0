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

scenes: {}
