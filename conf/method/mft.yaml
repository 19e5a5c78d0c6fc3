# @package _global_
# MFT (Neoral et al., WACV 2024): per frame, the least uncertain of the flow chains from
# reference frames t - 1, 2, 4, ..., 32 and the query frame; uncertainty and occlusion from
# the forward-backward check of any flow component (weight-free with the default flow=dis).
#   python -m tapkit +method=mft [flow=raft] [tracker.deltas=[1,2,4,8]]
#   ... tracker.recover_frames=1 tracker.fallback=previous   (occlusion flags that recover, as
#       flow_chain's: tools OA near flow_chain's, AJ 0.1-0.7 lower; docs/results.md)
#   ... tracker.max_disagreement=null tracker.appearance_threshold=null   (MFT as published)
defaults:
  - override /tracker: mft
  - override /matcher: none
  - override /mask: none
  - override /rigidity: none
