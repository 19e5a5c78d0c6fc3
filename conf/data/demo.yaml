# @package data
# The built-in synthetic surgical scene: generated once into the cache (exact ground truth,
# tool masks), then read back with the SurgicalMotion reader. The primary config's default.
#   python -m tapkit +method=flow_chain                      (data=demo is the default)
#   python -m tapkit +method=flow_chain data.difficulty=hard data.seed=3
kind: demo
seed: 0                 # the scene's only source of randomness
num_frames: 40          # T
width: 320              # W, pixels
height: 256             # H, pixels
difficulty: medium      # easy | medium | hard
num_instruments: 2      # 1 or 2 graspers
out_of_view: occluded   # ground truth out of view: occluded (TAP-Vid) | unlabelled (paper script)
resolution: null        # working [w, h] (one may be -1 to keep the aspect ratio); null: input size
max_frames: null        # keep at most this many frames (after stride); null: all
stride: 1               # keep every stride-th frame
