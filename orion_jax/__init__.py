"""orion-jax: ORION ordinal neural-collapse pretraining and NoMaD in JAX, with an MJX arena."""

__version__ = "0.1.0"
