"""The SITL: the simulated vehicle (``autopilot.plant`` + ``autopilot.rules``) as a MAVLink vehicle on UDP.

``config`` (``configs/sitl.toml``), ``faults`` (link faults), ``endpoint`` (one UDP link), ``messages``
(what it sends, an encoder per message id), ``commands`` (what it does with what it receives),
``server`` (the asyncio vehicle), ``handle`` (the same in a thread), ``cli`` (``esaf2c-sitl``,
``python -m sim_bridge.sitl``) and ``pytest_plugin`` (the ``sitl_vehicle`` fixture). Kept light: the
pytest plugin is imported at every test session's start.
"""
