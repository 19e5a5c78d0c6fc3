"""The abstract base of each component kind, with its contract.

One module per kind: :mod:`.flow`, :mod:`.matcher`, :mod:`.mask`, :mod:`.deformation`,
:mod:`.rigidity`, :mod:`.tracker`; :mod:`.weights` finds checkpoints for weighted ones.
"""

from tapkit.components.base import ComponentConfig

__all__ = ["ComponentConfig"]
