# @package _global_
# MFT (Neoral et al., WACV 2024): per frame, the least uncertain of the flow chains from
# reference frames t - 1, 2, 4, ..., 32 and the query frame; uncertainty and occlusion from
# the forward-backward check of any flow component (weight-free with the default flow=dis).
#   python -m tapkit +method=mft [flow=raft] [tracker.deltas=[1,2,4,8]]
defaults:
  - override /tracker: mft
  - override /matcher: none
  - override /mask: none
  - override /rigidity: none
