# @package _global_
# OmniMotion (Wang et al., ICCV 2023): test-time optimisation of a quasi-3-D canonical volume
# with Real-NVP bijections, supervised by pairwise flow alone. No tool masks, no matches, no
# rigidity prior: the baseline SurgMotion adds its three terms to.
#   python -m tapkit +method=omnimotion [flow=raft] [preset=paper trainer=gpu]
defaults:
  - override /tracker: tto
  - override /mask: none
  - override /matcher: none
  - override /rigidity: none

loss:
  mask:
    value: 0.0
  rigidity:
    value: 0.0
  long_term:
    value: 0.0
train:
  tool_point_share: 0.0
