"""Prior transforms -> prior superpoint correspondences and anchors (NumPy, in the pipeline)."""

from psreg_jax.priors.encode import PriorConfig, prior_arrays

__all__ = ["PriorConfig", "prior_arrays"]
