"""jax-interp-drive: interpretable latent-SAC driving in JAX."""
