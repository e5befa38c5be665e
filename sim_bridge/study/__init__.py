"""The offline study (``esaf2c-study``): the paper's Section VI cases flown by every controller, and the tuner.

``config`` (``configs/study.toml`` and the controller parameters it flies), ``references`` (the app's
missions sampled at the control rate), ``closed_loop`` (controllers on the plant, batch and scalar),
``statistics`` (per-run metrics, seed statistics, winners), ``run`` (a study run and its reports),
``report`` (tables, CSV, JSON), ``tune`` (the fair tuner), ``figures`` (PNGs; matplotlib), ``cli``
(``run`` and ``tune``; ``sim_bridge.cli`` is ``esaf2c-study``) and ``data`` (the paper's tables, the tuner's
output). Arrows point from ``cli`` down to ``config``; only ``cli`` imports ``figures``.
"""
