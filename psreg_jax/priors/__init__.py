"""Prior transforms -> prior superpoint correspondences and anchors (NumPy, in the pipeline)."""

from psreg_jax.priors.encode import PriorConfig, prior_arrays, training_prior

__all__ = ["PriorConfig", "prior_arrays", "training_prior"]
