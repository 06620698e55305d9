"""ROS 2 robots for the robot bridge, with no ROS installation: the bridge's (v, w) as
``geometry_msgs/Twist`` or ``TwistStamped`` over Zenoh, the robot's ``nav_msgs/Odometry`` back.

- ``cdr``: hand-written CDR of Twist, TwistStamped (encode, decode) and Odometry (decode; encode
  for tests and simulated robots), with typed errors (``CdrError`` and subclasses).
- ``rmw_zenoh``: what rmw_zenoh puts on Zenoh, as pure functions: data keys, type names and RIHS01
  hashes, the entity GID (XXH3-128 of the liveliness key), the 33-byte attachment, graph liveliness
  tokens (NN, MP, MS) and their parser.
- ``driver``: ``Ros2Config`` (the ``[ros2]`` table) and ``Ros2Driver`` (``send(v, w)``, ``close()``,
  ``last_odom``, ``odometry()``), modes ``rmw_zenoh`` and ``plain`` (zenoh-bridge-ros2dds, zenoh-pico).

See ``robot_bridge/ros2/README.md`` for the mapping and the first-real-robot checklist.
Zenoh is imported only inside the driver's methods: ``cdr`` and ``rmw_zenoh`` need nothing.
"""
from .cdr import (CdrError, CdrHeaderError, CdrStringError, CdrTruncatedError, Odometry, Twist, TwistStamped,
                  decode_odometry, decode_twist, decode_twist_stamped, encode_odometry, encode_twist,
                  encode_twist_stamped)
from .driver import (Ros2Config, Ros2ConfigError, Ros2Driver, make_ros2_driver, open_robot_session,
                     ros2_config_from_dict)

__all__ = ["CdrError", "CdrHeaderError", "CdrStringError", "CdrTruncatedError", "Odometry", "Ros2Config",
           "Ros2ConfigError", "Ros2Driver", "Twist", "TwistStamped", "decode_odometry", "decode_twist",
           "decode_twist_stamped", "encode_odometry", "encode_twist", "encode_twist_stamped",
           "make_ros2_driver", "open_robot_session", "ros2_config_from_dict"]
