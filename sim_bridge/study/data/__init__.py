"""The study's package data: the paper's Table 2 (disturbance step) and Table 3 (compute load), and the
tuner's output that ``run`` flies (``tuned.toml``)."""
