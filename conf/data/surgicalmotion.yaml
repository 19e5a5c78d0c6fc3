# @package data
# One sequence of the SurgicalMotion dataset, read as published:
#   ROOT/data/<seq>/color/*.jpg, ROOT/data/<seq>/mask/*.png, ROOT/Anotation/<seq>.pkl (or .npz)
#   python -m tapkit +method=surgmotion data=surgicalmotion data.root=/data/SurgicalMotion data.sequence=seq01
kind: surgicalmotion
root: ???               # the dataset root (holds data/ and Anotation/); relative to where you start
sequence: ???           # a folder name under ROOT/data
annotation: null        # an annotation .pkl/.npz to use instead of ROOT/Anotation/<seq>.*
mask_threshold: 127     # mask pixel (summed over RGB) above this is a tool
out_of_view: occluded   # (-1,-1) ground truth: occluded (TAP-Vid 'first') | unlabelled (paper script)
fps: 10.0               # frame rate recorded for the overlay video (the layout stores none)
resolution: null        # working [w, h] (one may be -1 to keep the aspect ratio); null: input size
max_frames: null        # keep at most this many frames (after stride); null: all
stride: 1               # keep every stride-th frame
