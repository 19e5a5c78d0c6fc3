# @package _global_
# CPU-sized (the default preset): the 40-frame 320x256 demo end to end (preprocessing,
# training, inference) within 10 minutes on 2 CPU cores of either kind this project runs on,
# in fp32 where the CPU has no native bf16 (AVX2-only, e.g. AMD EPYC) and in bf16 where it
# has (AVX-512 BF16 / AMX): train.precision=auto decides (tapkit.engine.precision).
# 600 steps of 8 pairs x 128 points x 6 samples per ray, widths 128. Measured fp32 steps on a
# quiet 2-core AVX2 host (docs/results.md): 16 samples 2.17 s, 8 samples 0.91 s, 6 samples
# 0.73 s, 4 samples 0.55 s; 800 steps at 16 samples were 27 min there, 600 x 6 is 8 min 15 s.
# On four synthetic clips (docs/results.md, "Fast on every CPU") it gives tools / tissue AJ
# 7.0 / 76.1 against 800 x 16's 8.4 / 79.3: the price of 10 minutes on an AVX2 laptop.
# The learning rates are 10x the reference's, which are tuned for 100k steps: at 500 steps on
# 20 demo frames omnimotion's tissue AJ is 36.9 at 1x, 73.8 at 5x, 78.5 at 10x (docs/results.md).
#   python -m tapkit +method=surgmotion flow=dis matcher=sift mask=files
#   python -m tapkit +method=omnimotion
#   python -m tapkit +method=surgmotion render.samples_per_ray=16 train.steps=800 \
#     train.interval_growth=0.04          (the previous preset: 2-3x the time)
size: fast               # component sizes (e.g. realnvp widths: tapkit/models/config.py)
# Long clips (docs/results.md, "Long clips"): the steps, the curriculum and the match budget
# follow the clip's length, and preprocess.schedule=auto (the default) bounds the flow pairs
# past 60 frames, so time grows linearly with T; the 40-frame demo keeps 600 steps, 0.055
# and 300 matched pairs. Set train.steps / train.interval_growth / preprocess.match_budget
# (with match_budget_per_frame=null) to fix them instead.
preprocess:
  matcher_pairs: budget
  match_budget_per_frame: 7.5   # matched pairs = 7.5 x T: 300 on the demo (SIFT ~70 ms a pair)
train:
  seed: ${seed}              # the run seed (top-level `seed`)
  steps: null                # = steps_per_frame x T: 600 on the 40-frame demo
  steps_per_frame: 15
  pairs_per_step: 8
  points_per_pair: 128
  start_interval: 8
  interval_growth: null      # reaches the longest interval with flow at 94 % of the steps:
  #                            0.055 on the demo (39 frames at step 564), 0.017 on 100 frames
  lr_code: 0.01
  lr_deform: 0.001
  lr_field: 0.003
  precision: auto            # bf16-mixed where the CPU runs bf16 natively, else 32-true
  checkpoint_every: 200
  log_every: 25
render:
  samples_per_ray: 6         # 3 in each of the tool and tissue depth layers
loss:
  scene_flow:
    points: 32      # N / 4
