"""JAX/Flax model: pure functions for the maths, Flax modules as thin parameter holders."""
