"""lf2wb_jax: training, measuring and showing LF2WB (Look Forward to Walk Backward) in JAX."""

__version__ = "0.1.0"
