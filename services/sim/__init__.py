"""The MuJoCo simulator of the rig with simulated moteus servos.

- :mod:`.model`: MJCF from the robot config and a course; start pose and boom/leg geometry helpers.
- :mod:`.servos`: simulated moteus servos (register writes, servo-side PD, limits, watchdog, faults).
- :mod:`.core`: :class:`~services.sim.core.SimCore`, the pure stepping core (no clock, no network).
- :mod:`.main`: ``hopper-sim``, the process (lockstep / real time, CAN over ``hopper_zenoh``).
- :mod:`.replay`: open-loop replay of a thesis run's torque commands.
- ``tools/identify/calibrate.py``: identification of the boom model from the thesis runs.
- :mod:`.drive`: a scripted moteus client (watchdog test, benchmark).
"""
