# @package _global_
# Chained optical flow with a forward-backward occlusion test: the paper's "RAFT" baseline
# row with flow=raft, a fast weight-free tracker with the default flow=dis.
#   python -m tapkit +method=flow_chain [flow=raft]
defaults:
  - override /tracker: flow_chain
  - override /matcher: none
  - override /mask: none
  - override /rigidity: none
