"""Checkpoint converters: OpenVLA, HF LLaMA and timm ViT layouts -> vla_jax parameter trees."""
