"""Formats and plumbing: what crosses a process or a file, below every package but the core.

``protocol`` (the wire protocol), ``recording`` (MCAP recordings: writer and reader),
``session_file`` (the simulator's ``.npz`` sessions), ``profiles`` (the sensor profiles of real
hardware), ``sources`` (SOURCE strings: the one parser) and ``queues`` (the drop-oldest queue).
It imports only the kinematics core (``model.pose``, ``model.rotations``, ``model.sensor``).
"""
