# @package _global_
# The paper's ablation table as ONE Hydra multirun: six rows of tool-mask loss / ARAP /
# long-term loss on or off (conf/experiment/ablation/*.yaml): none, mask, mask_arap, mask_lt,
# arap_lt, all. On the demo, give the weight-free supervisors and the true tool masks, so that
# the rows differ only in their losses:
#   python -m tapkit -m +method=surgmotion +experiment=ablation_grid flow=dis matcher=sift mask=files
#   python -m tapkit.bench.ablation multirun/<date>           # the table (markdown + CSV)
# Add seeds or clips to the sweep as usual: ... seed=0,1,2 data.difficulty=easy,hard
hydra:
  sweeper:
    params:
      +experiment/ablation: none,mask,mask_arap,mask_lt,arap_lt,all
