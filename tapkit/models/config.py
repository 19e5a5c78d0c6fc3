"""Config dataclasses of the deformation models and rigidity priors (light: no torch)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from tapkit.components.base import ComponentConfig

#: The widths that make each size (the fields RealNVPConfig leaves None): "paper" is the
#: reference's, "fast" the CPU-sized demo's, "test" seconds-sized smoke tests'.
_REALNVP_SIZES: dict[str, dict[str, Any]] = {
    "paper": {"coupling_hidden": 256, "coupling_layers": 3, "pe_proj_dim": 256, "code_dim": 128,
              "code_hidden": 256, "affine_hidden": 256, "field_hidden": 512, "field_layers": 3},
    "fast": {"coupling_hidden": 128, "coupling_layers": 3, "pe_proj_dim": 128, "code_dim": 64,
             "code_hidden": 128, "affine_hidden": 128, "field_hidden": 128, "field_layers": 3},
    "test": {"coupling_hidden": 32, "coupling_layers": 2, "pe_proj_dim": 32, "code_dim": 16,
             "code_hidden": 32, "affine_hidden": 32, "field_hidden": 32, "field_layers": 2},
}


@dataclass
class RealNVPConfig(ComponentConfig):
    """OmniMotion's deformation model: Real-NVP affine couplings conditioned on a per-frame
    latent code (GaborNet of time), an optional depth/time-conditioned 2-D affine pre-layer,
    and a canonical colour/density GaborNet on contracted canonical points.

    Defaults are the reference sizes (docs/reference.md §2), except ``affine_layers``: the
    reference's affine MLP has 8 layers only because of a misspelt keyword (docs/reference.md §2.2,
    section 7 item 13); tapkit defaults to the 2 it meant, and ``affine_layers=8`` reproduces
    the released model (2,010,129 bijection parameters). The widths come from the run's
    ``size`` (``preset=fast`` sets ``size: fast``) unless set here.
    """

    SIZES: ClassVar[dict[str, dict[str, Any]]] = _REALNVP_SIZES

    # Fields marked "(size)" are null by default: the run's `size` fills them (paper 256 / fast
    # 128 / test 32 ...: _REALNVP_SIZES); set one to override its size.
    name: str = "realnvp"
    num_couplings: int = 6  # affine coupling layers; each transforms one coordinate
    coupling_hidden: int | None = None  # (size) width of each coupling's s,t MLP
    coupling_layers: int | None = None  # (size) hidden layers of each s,t MLP
    pe_freqs: int = 4  # positional-encoding frequencies (pi * 2^f, f < pe_freqs)
    pe_proj_dim: int | None = None  # (size) width the encoded kept coordinates are projected to
    code_dim: int | None = None  # (size) per-frame latent code size (and each code projector's)
    code_hidden: int | None = None  # (size) width of the time GaborNet that produces the codes
    code_layers: int = 2  # hidden layers of the time GaborNet
    code_alpha: float = 4.5  # Gamma-prior shape parameter of the time GaborNet's filters
    affine: bool = True  # the (t, z)-conditioned 2-D affine before the couplings
    affine_layers: int = 2  # its MLP's Linear layers; the released reference has 8 by accident
    affine_hidden: int | None = None  # (size) its MLP width
    field_hidden: int | None = None  # (size) width of the canonical colour/density GaborNet
    field_layers: int | None = None  # (size) its hidden layers
    field_alpha: float = 3.0  # Gamma-prior shape parameter of its filters
    gabor_input_scale: float = 256.0  # GaborNet filter frequency scale (reference 256)
    s_clamp: float = 8.0  # |log-scale| clamp of each coupling
    coupling_order: str = "yxzyxz"  # which coordinate each coupling transforms (seed 1234's)
    contraction: bool = True  # mip-NeRF-360 contraction before the canonical field


@dataclass
class KMeansARAPConfig(ComponentConfig):
    """As-rigid-as-possible prior over K-means motion clusters of lifted 3-D tool points.

    Clusters come from batched Lloyd iterations in torch on the training device (features
    ``[x_i - x_j, x_i, x_j]``, detached; deterministic farthest-point initialisation), not
    scikit-learn's ``KMeans(n_init=10)``: labels can differ from the reference's on
    ambiguous data, never on well-separated motions.
    """

    name: str = "kmeans_arap"
    clusters: int = 2  # K of K-means (the reference uses 2)
    iterations: int = 10  # Lloyd iterations (batched, on the training device)
    form: str = "distance"  # "distance": pairwise-distance preservation (true ARAP);
    #                         "reference": the reference's |displacement| comparison
    differentiable: bool = True  # False reproduces the reference (no gradient at all)
    max_points: int = 256  # tool points per pair used (beyond this, the first ones: the
    #                        sampler draws points in random order); cost is O(max_points^2)
