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
# switch the tool terms on early enough for short runs, more points on the tools, and tool and
# tissue depth layers. (The
# differentiable distance-preserving ARAP is rigidity=kmeans_arap's default.)
defaults:
  - override /tracker: tto
  - override /flow: raft
  - override /matcher: loftr
  - override /mask: sam
  - override /deformation: realnvp
  - override /rigidity: kmeans_arap

loss:
  # The mask loss and ARAP are in normalised image units (1 px = 2 / (W - 1), 0.006 at 320 px):
  # the paper's weight 1 would leave them ~100x weaker than the pixel flow loss; 100 makes a
  # tool point 1 px off its tool cost about what 1 px of flow error costs (docs/methods.md).
  mask:                 # reference: weight 1 as a step at 20 % of the run
    value: 100.0
    start: 0.02
    end: 0.1
    form: distance      # the signed-distance form (reference: one-sided MSE on the mask)
  rigidity:             # reference: weight 1 as a step at 20 % (and no gradient)
    value: 100.0
    start: 0.02
    end: 0.1
  long_term:            # paper weight 0.3 from the first step (pixels, like the flow loss)
    value: 0.3
    start: 0.0
    end: 0.0
    match_fraction: 0.25  # 64 of 256 points per pair are matches, as the reference
  # tapkit's tool-motion term (not the paper's; docs/methods.md): tool points go where their
  # instrument's estimated 2-D motion (tapkit.tools, as +method=tool_chain, drift-corrected by
  # the instruments' texture) takes them. From 30 % of the run, once the flow has laid out the
  # scene: from the first step it cost tissue AJ on the clips measured (docs/results.md).
  tool_motion:
    value: 1.0
    start: 0.3
    end: 0.4
  flow:
    validity: and
  flow_grad:
    validity: and
  # Tools and tissue in depth layers of their own (docs/methods.md "Tool and tissue layers"):
  # tools in front of the middle of the depth range, tissue behind it, and each training
  # point moving with its own layer, so the tool terms do not drag the tissue.
  layers:
    value: 1.0
    start: 0.02
    end: 0.1
render:
  layered_correspondence: true
# The depth/time affine before the couplings with one more layer (3 Linear layers, the
# intended design's 2 + 1): an instrument's long moves (the tool-motion term) and the tissue's
# small ones are per-frame affines apart in depth, which two layers blend into a shift of all
# the tissue (docs/results.md). The reference's accidental 8: +experiment=reference. (A realnvp
# option: with another deformation model, drop it with ~deformation.affine_layers.)
deformation:
  affine_layers: 3
tracker:
  # Instruments are in front of the tissue: tissue predicted on a tool is hidden by it
  # (tapkit.engine.occlusion; the reference has only the depth-order test).
  mask_occlusion: tissue
  # Each query lifted from its own layer (on a tool mask in its frame: the tool layer).
  layered_lift: true
train:
  tool_point_share: 0.25      # a quarter of each pair's flow points on the tools
  tool_flow_max_interval: 2   # flow on instruments is wrong further apart (docs/methods.md)
  tool_match_share: 0.5       # half of a pair's match points on tools, when it has some
  match_pair_share: 0.25      # a quarter of the pairs drawn among the long-range match pairs
