"""The simulated world, in rooms that import only downwards: ``world`` (the rigid body and its surroundings),
``autopilot`` (modes, rules, onboard loops, the plant), ``sitl`` (the MAVLink vehicle), ``study`` (the
paper's cases and the tuner), ``bench`` (the speed figures) and ``cli`` (``esaf2c-study``).

May import ``esaf2c_offboard`` (its controllers, metrics, missions, config loader and wire helpers; the
benches fly the app itself); the app never imports this (``tests/test_architecture.py``).
"""
