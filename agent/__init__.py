"""The Vision Agent: SARSA(lambda) with LEM learning to drive a sensorless robot to targets seen in
an uncalibrated omnidirectional camera image.

Two sides (README.md, "Layout"): the live agent process (``node`` and the modules it wires: the
pure ``controller``, ``peers``, ``policy_keeper``, ``perception``, ...), which never imports the
simulator, and the offline side (``kernel``, ``train``, ``experiments``, ``gym_env``), which steps
the models of ``worldmodel`` directly. Both share the learning problem (``config``, ``state``,
``lem``) and the SARSA(lambda) update (``sarsa``).

The Gymnasium environment ``"odvs/VisionAgent-v0"`` is registered by importing ``agent.gym_env``
(or by naming the module in the id, ``gymnasium.make("agent.gym_env:odvs/VisionAgent-v0")``).
"""
