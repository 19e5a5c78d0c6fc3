"""tapkit-loftr: LoFTR (kornia) as a tapkit ``matcher`` component.

Importing this package is light: the plugin module (:mod:`tapkit_loftr.plugin`) and the config
(:mod:`tapkit_loftr.config`) import neither torch nor kornia; the model lives in
:mod:`tapkit_loftr._core` and is imported when a run builds ``matcher=loftr``.
"""

__version__ = "0.1.0"
