"""The values: named ablation arms and size presets (the config types live in vla_jax)."""
