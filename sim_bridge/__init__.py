"""The simulated world: quadrotor plant, disturbances, SITL vehicle and the offline study.

May import ``esaf2c_offboard.control`` and ``esaf2c_offboard.metrics``; the app never imports this.
"""
