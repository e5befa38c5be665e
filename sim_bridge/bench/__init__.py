"""``esaf2c-study bench``: the speed figures with their targets, medians of repeated runs.

``core`` times the fuzzy core and the controllers and runs every suite, ``study`` the whole Monte
Carlo and the scalar path's real-time factor, ``app`` the app's latency and highest loop rate.
"""
