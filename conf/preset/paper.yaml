# @package _global_
# The reference's sizes and schedule (REFERENCE.md sections 2 and 4): 100k steps of 8 pairs x
# 256 points x 32 samples per ray, the RealNVPConfig default widths (256 couplings, 512
# field), all-pairs flow, LR halved every 20k. About 2.4 TFLOP per step: hours on a GPU,
# weeks on a CPU.
#   python -m tapkit +method=surgmotion preset=paper trainer=gpu     (precision auto: bf16
#                                                        autocast where the GPU has it)
#   python -m tapkit +method=surgmotion preset=paper trainer=gpu train.precision=32-true
# The affine pre-layer keeps its intended 2 layers; +experiment=reference restores the
# released code's accidental 8 (REFERENCE.md 2.2, 7.13).
size: paper               # component sizes (e.g. realnvp widths: tapkit/models/config.py)
train:
  seed: ${seed}              # the run seed (top-level `seed`)
  steps: 100000
  pairs_per_step: 8
  points_per_pair: 256
  start_interval: 20
  interval_growth: 0.0005    # 20 + step / 2000
  lr_decay_every: 0.2        # x0.5 every 20k steps
  checkpoint_every: 5000
  log_every: 100
render:
  samples_per_ray: 32
loss:
  scene_flow:
    points: 64      # N / 4
