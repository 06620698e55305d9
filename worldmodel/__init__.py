"""The physical models of the learning problem (SPEC section 1): the catadioptric camera
(``camera``) and the robot's unicycle kinematics (``kinematics``).

Both the offline trainer (``agent.kernel``) and the simulated world (``simworld``) use them; the
live agent reads only their configuration (``CameraConfig``, ``RobotConfig``, through
``agent.config.LearningConfig``) and never imports the simulator.
"""
