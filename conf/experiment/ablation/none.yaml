# @package _global_
# Ablation row "none": no tool-mask loss, no ARAP, no long-term loss (OmniMotion's losses, same supervisors).
# A term that is on keeps the method's weight and schedule; one that is off gets weight 0.
#   python -m tapkit +method=surgmotion +experiment/ablation=none flow=dis matcher=sift mask=files
# All six rows in one multirun: +experiment=ablation_grid (conf/experiment/ablation_grid.yaml).
loss:
  mask:
    value: 0.0
  rigidity:
    value: 0.0
  long_term:
    value: 0.0
