"""simworld: the physical world, simulated (SPEC section 1).

The catadioptric camera model (``simworld.camera``) and the robot's kinematics
(``simworld.kinematics``). The process that renders frames and plays the robot platform over Zenoh
arrives with the distributed system; the offline trainer in ``agent`` uses these models directly.
"""
