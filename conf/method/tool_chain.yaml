# @package _global_
# Tool chain (issue 13): points on instruments carried by each instrument's 2-D similarity
# motion, estimated from the tool masks (outline alignment) and the flow inside them (RANSAC),
# its drift corrected every frame against a key frame's texture (tracker.motion.photometric,
# on); optionally, on articulating parts (jaws, wrist), plus the part's own residual flow
# (tracker.motion.parts=true; off by default: it brings the drift back);
# tissue points by MFT (tracker.tissue=mft, the default; flow_chain: chained adjacent flow) on
# flow whose values under the tools are filled from the tissue around them; occlusion from the
# masks (tools in front of tissue). Training-free, weight-free.
#   python -m tapkit +method=tool_chain                      (the demo, with its masks)
#   python -m tapkit +method=tool_chain data=video data.path=clip.mp4 mask=color
defaults:
  - override /tracker: tool_chain
  - override /matcher: none
  - override /mask: files
  - override /rigidity: none
