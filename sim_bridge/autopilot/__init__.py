"""The simulated vehicle's autopilot: mode tables, the rules (arming, modes, failsafes, position control)
and the onboard loops cascade, with the plant they make of the world's body (``plant.Quadrotor``).

Pure; imports ``sim_bridge.world`` only.
"""
