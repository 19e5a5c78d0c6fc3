# @package _global_
# CPU-sized (the default preset): the 40-frame 320x256 demo end to end (preprocessing,
# training, inference) within 10 minutes on 2 CPU cores (docs/results.md has the measured
# time: 9 min 28 s end to end, 0.65 s per step in the run): 800 steps, the rest is
# preprocessing (~50 s), loading the flows (~15 s) and start-up. Widths 128, 8 pairs x 128
# points x 16 samples, bf16 autocast (AVX-512 BF16 / AMX where the CPU has them).
# The learning rates are 10x the reference's, which are tuned for 100k steps: at 500 steps on
# 20 demo frames omnimotion's tissue AJ is 36.9 at 1x, 73.8 at 5x, 78.5 at 10x (docs/results.md).
#   python -m tapkit +method=surgmotion flow=dis matcher=sift mask=files
#   python -m tapkit +method=omnimotion
preprocess:
  matcher_pairs: budget
  match_budget: 300          # matched pairs (SIFT: ~70 ms per pair here)
train:
  seed: ${seed}              # the run seed (top-level `seed`)
  steps: 800
  pairs_per_step: 8
  points_per_pair: 128
  start_interval: 8
  interval_growth: 0.04      # reaches the 40-frame demo's 39 frames at step 775
  lr_code: 0.01
  lr_deform: 0.001
  lr_field: 0.003
  precision: auto            # bf16-mixed where the CPU runs bf16 natively, else 32-true
  checkpoint_every: 200
  log_every: 25
render:
  samples_per_ray: 16
loss:
  scene_flow_points: 32      # N / 4
deformation:                 # realnvp sizes
  coupling_hidden: 128
  pe_proj_dim: 128
  code_dim: 64
  code_hidden: 128
  affine_hidden: 128
  field_hidden: 128
