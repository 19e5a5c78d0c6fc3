# @package data
# A frame folder with sparse point labels, e.g. shared/data/real/horsejump-high:
#   PATH/color/*.jpg, PATH/masks/*.png (optional), PATH/tracks.npz
#   python -m tapkit +method=flow_chain data=davis_sparse data.path=../shared/data/real/horsejump-high
kind: sparse
path: ???               # the clip folder; relative to where you start
tracks: null            # a label .npz to use instead of PATH/tracks.npz
mask_threshold: 127     # mask pixel (summed over RGB) above this is True
fps: 10.0               # frame rate recorded for the overlay video
resolution: null        # working [w, h] (one may be -1 to keep the aspect ratio); null: input size
max_frames: null        # keep at most this many frames (after stride); null: all
stride: 1               # keep every stride-th frame
