"""Neural components: the Real-NVP deformation model, the canonical field, rigidity priors."""
