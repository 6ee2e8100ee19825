"""vla_jax: dexterous collaborative vision-language-action models in JAX."""
