# @package data
# One video of a TAP-Vid pkl (DAVIS, Kinetics, RGB-Stacking), with its ground truth.
#   python -m tapkit +method=flow_chain data=tapvid data.path=tapvid_davis.pkl data.video=horsejump-high
kind: tapvid
path: ???               # the .pkl (or pickle-free .npz) file; relative to where you start
video: null             # video name or index in the file; null: the first
query_mode: first       # first (one query per track, first visible frame) | strided
query_stride: 5         # spacing of query frames in strided mode
resolution: null        # working [w, h] (one may be -1 to keep the aspect ratio); null: input size
max_frames: null        # keep at most this many frames (after stride); null: all
stride: 1               # keep every stride-th frame
