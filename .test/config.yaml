# A small configuration for the workflow test and CI: a few Lego views at 50×50, a tiny NeRF,
# a few hundred steps. Use with: snakemake --configfile .test/config.yaml --config lego_source=...
resolution: 50
downscale: 1
model: nerf
nerf: {depth: 4, width: 64, skip: 2, pe_freqs: 6, include_input: true}
train: {iterations: 300, batch_rays: 512, samples: 32, lr: 5.0e-3, lr_final: 5.0e-4,
        checkpoint_every: 100, log_every: 25}
evaluate: {every: 1, samples: 32, video_frames: 4, video_fps: 4}
