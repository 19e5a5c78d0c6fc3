# @package _global_
# Ablation row "mask_arap": tool-mask loss + ARAP.
# A term that is on keeps the method's weight and schedule; one that is off gets weight 0.
# tapkit's tool-motion term (not the paper's) is off in every row, as in the paper's table;
# loss.tool_motion.value=1 on the command line puts it in each.
#   python -m tapkit +method=surgmotion +experiment/ablation=mask_arap flow=dis matcher=sift mask=files
# All six rows in one multirun: +experiment=ablation_grid (conf/experiment/ablation_grid.yaml).
loss:
  tool_motion:
    value: 0.0
  long_term:
    value: 0.0
