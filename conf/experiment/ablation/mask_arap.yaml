# @package _global_
# Ablation row "mask_arap": tool-mask loss + ARAP.
# A term that is on keeps the method's weight and schedule; one that is off gets weight 0.
#   python -m tapkit +method=surgmotion +experiment/ablation=mask_arap flow=dis matcher=sift mask=files
# All six rows in one multirun: +experiment=ablation_grid (conf/experiment/ablation_grid.yaml).
loss:
  long_term:
    value: 0.0
