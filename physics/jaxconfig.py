"""JAX set-up of the physics layer: float64 everywhere. Imported by every module that uses JAX."""

import jax

jax.config.update("jax_enable_x64", True)
