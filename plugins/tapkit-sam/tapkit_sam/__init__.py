"""tapkit-sam: SAM / MedSAM (segment-anything) as a tapkit ``mask`` component.

Importing this package is light: the plugin module (:mod:`tapkit_sam.plugin`) and the config
(:mod:`tapkit_sam.config`) import neither torch nor segment-anything; the model lives in
:mod:`tapkit_sam._core` and the prompt carrying in :mod:`tapkit_sam.carry`.
"""

__version__ = "0.1.0"
