"""The VLA model: ViT encoders with FiLM, projector, LLaMA decoder with LoRA, action and hand heads."""
