"""Inference: a trained checkpoint as a policy, and the compiled programs that run it fast.

`policy` (numpy only: the staged-policy interface and its `PolicySpec`), `predict` (the compiled
predict path), `paired_vits` and `packing` (what makes it fast), `checkpoint_policy` (loading a
checkpoint's parameters and self-description).
"""
