"""Control: the visual servo and what it needs (docs/method.md §4–5).

Where the paper's equations live:

- ``servo``: the servo law of eq 25 in its period: the image error through the damped
  pseudo-inverse of the motor–image Jacobian (eq 19–24, ``projkin.geometry.jacobian``), the
  markers bridged over short losses, image jumps refused, the way back when markers are lost.
- ``law``: eq 25's linear algebra: the image error, the damped pseudo-inverse.
- ``goal``: the goal configuration by image inverse kinematics (the model law), and the planned
  command under the acceleration limit (§5).
- ``settle``: the settle phase near the target: measurements averaged, the mean cancelled (§5).
- ``view``: the markers kept in view, the step's line search, the innovation test (§5).
- ``config``: the servo's settings and its command.
- ``safety``: joint limits and the speed cap on every command, time stamps, the watchdog.
- ``image_ik``: image inverse kinematics, the configuration whose predicted images are the
  target's (§4–5).
- ``targets``: target images checked against the model and the epipolar geometry (§5).
- ``image_speed``: images matched with the configuration at their exposure, and the commands'
  predicted image motion kept within what detection survives.
- ``latency``: the plant's response to the commands (its latency).
- ``camera_watch``: a camera that moved, named (the arm held) or tracked by resection (§12).
- ``more_cameras``: the servo over three or more cameras, one pair steering at a time (§12).

The names most code needs are re-exported here.
"""

from projkin.control.config import ServoCommand, ServoConfig
from projkin.control.safety import TimeStamps, Watchdog, safe_command
from projkin.control.servo import Servo
from projkin.control.targets import check_target, target_refusal

__all__ = [
    "Servo",
    "ServoCommand",
    "ServoConfig",
    "TimeStamps",
    "Watchdog",
    "check_target",
    "safe_command",
    "target_refusal",
]
