"""The Vision Agent: SARSA(lambda) with LEM learning to drive a sensorless robot to targets seen in
an uncalibrated omnidirectional camera image (``config``, ``state``, ``kernel``, ``train``, ...).

Importing the package registers the Gymnasium environment ``"odvs/VisionAgent-v0"``
(``agent.gym_env.VisionAgentEnv``; the module is imported only when the environment is made)::

    import gymnasium, agent
    env = gymnasium.make("odvs/VisionAgent-v0", height_m=2.4)

It is registered with ``max_episode_steps=None``: the environment truncates at the config's step
limit itself, so ``make`` adds no second ``TimeLimit``.
"""
import gymnasium as _gymnasium

ENV_ID = "odvs/VisionAgent-v0"

if ENV_ID not in _gymnasium.registry:
    _gymnasium.register(id=ENV_ID, entry_point="agent.gym_env:VisionAgentEnv", max_episode_steps=None)
