"""robot_bridge: one per robot, the single arbiter of who drives it (safety core and drivers).

Not built yet: it arrives with the distributed system. It will never import ``agent`` or ``simworld``.
"""
