"""Control: the visual servo and what it needs (docs/method.md §4–5).

Where the paper's equations live:

- ``servo``: the servo law of eq 25 (the image error through the damped pseudo-inverse of the
  motor–image Jacobian, eq 19–24), with the settle phase, the goal from image IK, the view of the
  markers and the recovery when they are lost.
- ``image_ik``: image inverse kinematics: the joint configuration whose predicted images are the
  target's (§4–5).
- ``targets``: target images checked against the model and the epipolar geometry (§5).
- ``image_speed``: images matched with the configuration at their exposure, and the commands'
  predicted image motion kept within what detection survives.
- ``latency``: the plant's response to a command (its latency and acceleration).

The names most code needs are re-exported here.
"""

from projkin.control.servo import ServoCommand, ServoConfig, Servo, TimeStamps, Watchdog, safe_command, target_refusal
from projkin.control.targets import check_target

__all__ = ["Servo", "ServoCommand", "ServoConfig", "TimeStamps", "Watchdog", "check_target", "safe_command",
           "target_refusal"]
