"""Named experiments (`registry.py`), the thin entry point `run.py`, and the notebooks."""
