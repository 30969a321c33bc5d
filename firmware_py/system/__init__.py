"""The one wiring path: from a deployment config to a running system.

``setup``: the controller and reference of a run (scheme, gains, trajectory, model) and its
scoring; ``deploy``: ``nnctl run`` on the robot control PC. ``nnctl hil`` goes through the same
code against the emulator it starts (hil.harness).
"""
