"""Data pipeline: raw recordings, post-processing, the TFDS dataset, statistics and the loader."""
