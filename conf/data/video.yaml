# @package data
# Your own video: an mp4 / avi / mov file or a folder of frames, with optional query points
# and tool masks. Without a query file, a grid of points is tracked from data.grid_frame.
#   python -m tapkit +method=flow_chain data=video data.path=clip.mp4
#   python -m tapkit +method=flow_chain data=video data.path=frames/ data.queries=points.npy data.masks=masks/
kind: video
path: ???               # mp4 / avi / mov file or frame folder; relative to where you start
queries: null           # .npy / .txt of (t, y, x[, group]) rows, pixels of the input frames
masks: null             # folder of tool masks (one PNG per frame, 0 / 255)
grid_step: 16           # grid spacing in pixels, used when no queries are given
grid_frame: 0           # the frame the grid is queried at
grid_margin: null       # grid distance from the border in pixels; null: grid_step / 2
mask_threshold: 127     # mask pixel (summed over RGB) above this is a tool
stream: auto            # decode frames when used, not held: auto = when data.resolution
                        # is smaller and the decoded frames would pass stream_above_mb
stream_above_mb: 1024
resolution: null        # working [w, h] (one may be -1 to keep the aspect ratio); null: input size
max_frames: null        # keep at most this many frames (after stride); null: all
stride: 1               # keep every stride-th frame
