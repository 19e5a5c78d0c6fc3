# @package _global_
# SurgMotion (Zhan et al. 2024): OmniMotion + a tool-mask loss, an as-rigid-as-possible
# prior over K-means motion clusters of tool points, and a long-term loss on long-range
# matches. The paper's components: RAFT flow, LoFTR matches, SAM/MedSAM masks (each falls
# back to dis / sift / the clip's masks or color, with a recorded warning, when its
# checkpoint is not on disk).
#   python -m tapkit +method=surgmotion
#   python -m tapkit +method=surgmotion flow=dis matcher=sift mask=files   (weight-free)
#   python -m tapkit +method=surgmotion +experiment=reference              (the released code)
# tapkit's defaults depart from the released code where it is broken (docs/methods.md):
# the distance-field mask loss, a differentiable true ARAP, AND flow validity, schedules that
# switch the tool terms on early enough for short runs, and more points on the tools. (The
# differentiable distance-preserving ARAP is rigidity=kmeans_arap's default.)
defaults:
  - override /tracker: tto
  - override /flow: raft
  - override /matcher: loftr
  - override /mask: sam
  - override /deformation: realnvp
  - override /rigidity: kmeans_arap

loss:
  mask:                 # paper weight 1; reference: a step at 20 % of the run
    value: 1.0
    start: 0.02
    end: 0.1
  rigidity:             # paper weight 1; reference: a step at 20 % (and no gradient)
    value: 1.0
    start: 0.02
    end: 0.1
  long_term:            # paper weight 0.3 from the first step
    value: 0.3
    start: 0.0
    end: 0.0
  match_fraction: 0.25  # 64 of 256 points per pair are matches, as the reference
  mask_loss: distance
  flow_validity: and
train:
  tool_point_share: 0.25
