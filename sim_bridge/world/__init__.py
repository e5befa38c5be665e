"""The simulated world: the quadrotor's rigid body and its batch twin, its parameters, wind, noise, ground effect.

Pure; imports nothing else of ``sim_bridge``. The autopilot (``sim_bridge.autopilot``) drives the body.
"""
