"""Config dataclasses of the deformation models and rigidity priors (light: no torch)."""

from __future__ import annotations

from dataclasses import dataclass

from tapkit.components.base import ComponentConfig


@dataclass
class RealNVPConfig(ComponentConfig):
    """OmniMotion's deformation model: Real-NVP affine couplings conditioned on a per-frame
    latent code (GaborNet of time), an optional depth/time-conditioned 2-D affine pre-layer,
    and a canonical colour/density GaborNet on contracted canonical points.

    Defaults are the reference sizes (REFERENCE.md section 2); ``preset=fast`` shrinks them.
    """

    name: str = "realnvp"
    num_couplings: int = 6  # affine coupling layers; each transforms one coordinate
    coupling_hidden: int = 256  # width of each coupling's s,t MLP
    coupling_layers: int = 3  # hidden layers of each s,t MLP
    pe_freqs: int = 4  # positional-encoding frequencies of the two kept coordinates
    pe_proj_dim: int = 256  # width the encoded coordinates are projected to
    code_dim: int = 128  # per-frame latent code size
    code_hidden: int = 256  # width of the time GaborNet that produces the codes
    code_layers: int = 2  # layers of the time GaborNet
    affine: bool = True  # the (t, z)-conditioned 2-D affine before the couplings
    affine_layers: int = 2  # its MLP depth; the reference has 8 by accident (REFERENCE 2.2)
    affine_hidden: int = 256  # its MLP width
    field_hidden: int = 512  # width of the canonical colour/density GaborNet
    field_layers: int = 3  # its hidden layers
    s_clamp: float = 8.0  # |log-scale| clamp of each coupling
    coupling_order: str = "yxzyxz"  # which coordinate each coupling transforms
    contraction: bool = True  # mip-NeRF-360 contraction before the canonical field


@dataclass
class KMeansARAPConfig(ComponentConfig):
    """As-rigid-as-possible prior over K-means motion clusters of lifted 3-D tool points."""

    name: str = "kmeans_arap"
    clusters: int = 2  # K of K-means (the reference uses 2)
    iterations: int = 10  # Lloyd iterations (batched, on the training device)
    form: str = "distance"  # "distance": pairwise-distance preservation (true ARAP);
    #                         "reference": the reference's |displacement| comparison
    differentiable: bool = True  # False reproduces the reference (no gradient at all)
    max_points: int = 256  # tool points per pair used (subsampled beyond this)
