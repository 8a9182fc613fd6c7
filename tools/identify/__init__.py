"""System identification of the rig and the closed loop (dev tools, run from the repo root):

- ``python -m tools.identify.calibrate``: the sim's boom, servo and rotor values from the thesis runs;
- ``python -m tools.identify.closed_loop``: the in-process lockstep loop of every core; ``--identify-launch`` and
  ``--identify-heights`` print the launch table (``[control.launch_table]``).
"""
