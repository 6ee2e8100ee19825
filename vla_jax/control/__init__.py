"""Robot-side control logic shared by serving and closed-loop evaluation (numpy only, no JAX)."""
