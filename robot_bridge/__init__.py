"""robot_bridge: one per robot, the single arbiter of who drives it (safety core and drivers).

- ``core``: the pure safety core: ``Arbiter`` (lease, epochs, fencing, e-stop), ``Motion``
  (clamp, ramp, watchdog, stop burst), ``BridgeCore`` (both, plus what to publish).
- ``epochs``: ``EpochStore``, the durable highest granted epoch.
- ``drivers``: ``Driver`` protocol, ``SimDriver`` (simulated platform), ``UdpDriver`` (RBP/1
  robots over WLAN), ``RecordingDriver``; ``ros2``: ``Ros2Driver`` (rmw_zenoh, zenoh-bridge-ros2dds,
  zenoh-pico) with its CDR codec and rmw_zenoh keys and tokens.
- ``rbp``: the RBP/1 datagrams (command, telemetry) and sequence rules; ``emulator``: the
  reference RBP/1 robot (``odvs-bridge emulate-robot``).
- ``odometry``: ``OdometryReport`` (a driver's reading of the robot's odometry) and ``OdomWatch``
  (which odometry log lines are due).
- ``node``: ``run_bridge``, the Zenoh process around the core.
- ``config``: ``BridgeConfig`` and its TOML loader. ``cli``: ``odvs-bridge``.

It never imports ``agent`` or ``simworld``: processes meet only through ``protocol`` keys.
See ``robot_bridge/README.md`` for the guarantees and the state machine.
"""
from .config import BridgeConfig, BridgeConfigError, load_bridge_config
from .core import Arbiter, BridgeCore, LeaseEvent, Motion
from .epochs import EpochStore, EpochStoreError

__all__ = ["Arbiter", "BridgeConfig", "BridgeConfigError", "BridgeCore", "EpochStore", "EpochStoreError",
           "LeaseEvent", "Motion", "load_bridge_config"]
