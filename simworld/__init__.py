"""simworld: the physical world, simulated (SPEC section 1).

* ``camera``: the catadioptric camera model; ``kinematics``: the robot's unicycle step.
* ``world``: a world file (cameras with poses, robots); ``render``: synthetic 640x480 frames.
* ``tags``: the fiducial tags that tell robots apart (families, cells, the printable sheet).
* ``node``: the world process (``odvs-sim run``), playing every camera and the robot platform over Zenoh.
* ``operator`` and ``demo``: the site operator's view of a running system, and ``odvs-sim demo``.

The offline trainer in ``agent`` uses the models directly; the deployed agent never needs this package.
"""
