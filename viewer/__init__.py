"""Live viewing and recording with Rerun: the one door every process logs through and the entity
layout it writes (``recording``), and the hub that serves a live recording to viewers (``hub``)."""
