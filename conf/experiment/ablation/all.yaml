# @package _global_
# Ablation row "all": all three terms (SurgMotion).
# A term that is on keeps the method's weight and schedule; one that is off gets weight 0.
#   python -m tapkit +method=surgmotion +experiment/ablation=all flow=dis matcher=sift mask=files
# All six rows in one multirun: +experiment=ablation_grid (conf/experiment/ablation_grid.yaml).
{}
