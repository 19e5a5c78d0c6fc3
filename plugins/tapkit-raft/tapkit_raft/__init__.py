"""tapkit-raft: RAFT optical flow (torchvision) as a tapkit ``flow`` component.

Importing this package is light: the plugin module (:mod:`tapkit_raft.plugin`) and the config
(:mod:`tapkit_raft.config`) import neither torch nor torchvision; the model lives in
:mod:`tapkit_raft._core` and is imported when a run builds ``flow=raft``.
"""

__version__ = "0.1.0"
