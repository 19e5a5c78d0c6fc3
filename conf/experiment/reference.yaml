# @package _global_
# The released SurgMotion code's behaviour, knob by knob (REFERENCE.md sections 3, 4, 7), on top
# of +method=surgmotion, to reproduce published numbers or measure what tapkit's fixes buy:
#   python -m tapkit +method=surgmotion +experiment=reference preset=paper trainer=gpu
#   python -m tapkit +method=surgmotion +experiment=reference flow=dis matcher=sift mask=files
# It needs rigidity=kmeans_arap (the method's default): the rigidity keys below are its options.
preprocess:
  schedule: all               # every ordered pair, whatever the clip's length (§5)
deformation:
  affine_layers: 8            # the accidental 8-layer affine MLP (7.13)
loss:
  drop_max: true              # robust L1 drops the largest residual (7.16)
  flow:
    value: 1.0
    validity: or              # flow_valid OR in_range (7.2)
  mask:                       # weight 1 from step 20k of 100k, a step function
    value: 1.0
    start: 0.2
    end: 0.2
    form: reference           # one-sided bilinear MSE on the binary mask (7.4)
  rigidity:                   # likewise (and without gradient, below)
    value: 1.0
    start: 0.2
    end: 0.2
  long_term:                  # 0.3 from the first step
    value: 0.3
    start: 0.0
    end: 0.0
    match_fraction: 0.25      # 192 flow + 64 match points of 256
  flow_grad:                  # 0 -> 0.1 by 50k
    value: 0.1
    start: 0.0
    end: 0.5
    validity: or              # as the flow term (7.2)
  photometric:                # 0 -> 10 by 50k
    value: 10.0
    start: 0.0
    end: 0.5
  distortion:                 # 0 until 40k, 10 by 60k
    value: 10.0
    start: 0.4
    end: 0.6
  depth_range:
    value: 10.0
  scene_flow:
    value: 20.0
  sphere:
    value: 0.0
  layers:                     # no tool layer prior
    value: 0.0
    start: 0.0
    end: 0.0
  tool_motion:                # no tool-motion term (tapkit's, not the paper's)
    value: 0.0
tracker:
  mask_occlusion: "off"       # occlusion from depth order only
  out_of_frame: false         # a point predicted outside the frame may be visible
  window: null                # the whole clip in one fit
  layered_lift: false         # queries lifted from the whole ray
rigidity:
  differentiable: false       # computed on detached values: no gradient (7.1)
  form: reference             # |abs(d_a) - abs(d_b)|, a common-translation prior (3.4)
  clusters: 2
train:
  tool_point_share: 0.0       # tools get points only by their area
  tool_flow_max_interval: null  # tool flow supervised at every interval
  tool_match_share: 0.0       # match points drawn without regard to the tools
  match_pair_share: 0.0       # pairs drawn by the flow statistics only
  match_decay: true           # match points get the interval decay too (7.7)
  match_min_score: 0.5        # LoFTR mconf > 0.5 (meaningful for matcher=loftr)
  count_map_sampling: true
  adjacent_share: 0.5
  grad_clip: 0.0              # off (the reference's, when on, is per tensor)
  lr_code: 0.001
  lr_deform: 0.0001
  lr_field: 0.0003
  lr_decay: 0.5
  lr_decay_every: 0.2
render:
  layered_correspondence: false  # every point from its whole ray
  alpha_uses_interval: false  # alpha = 1 - exp(-sigma), no delta (7.15)
  renormalize: false          # composited points not renormalised (7.15)
  max_weight_inference: true  # use_max_loc
  stratified: true
