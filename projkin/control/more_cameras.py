"""The servo with more than two cameras (docs/interface.md, "More than two cameras").

The servo's law works on a pair of cameras (depth from the second). With three or more, one
`Servo` per pair is kept, each on the model seen through that pair, and every period the pair
that sees the markers best serves: the first two cameras while both see enough markers, else
the pair whose worse camera sees most. So the servo goes on when a camera loses all its
markers — a hand in front of it, a camera left out of a line — as long as two cameras see
enough. The pairs not serving are told the command sent (the motion in flight), so a switch
starts from where the arm is going.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass, field

import numpy as np

from projkin.control.config import ServoCommand, ServoConfig
from projkin.control.servo import Servo
from projkin.control.targets import outside_images
from projkin.geometry.camera import camera_lens
from projkin.geometry.stereo import triangulate
from projkin.model import ProjectiveModel


def pair_model(model: ProjectiveModel, a: str, b: str) -> ProjectiveModel:
    """The model seen through cameras ``a`` and ``b`` as its two cameras (``left``, ``right``),
    their lenses with them; no uncertainty (it is the first two cameras' fit)."""
    distortion = None
    if model.distortion is not None:
        distortion = {"model": model.distortion.get("model", "division")}
        for slot, name in (("left", a), ("right", b)):
            lens = camera_lens(model, name)
            distortion[slot] = None if lens is None else lens.to_json()
    return dataclasses.replace(
        model,
        P_left=model.camera(a),
        P_right=model.camera(b),
        camera_names=["left", "right"],
        more_cameras={},
        distortion=distortion,
        uncertainty=None,
    )


def transferred_targets(model: ProjectiveModel, targets: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Every camera's (M, 2) target: as given, or for a camera without one, the first two
    cameras' targets triangulated and projected by it (pinhole points through its lens)."""
    names = model.camera_names
    out = {n: np.asarray(targets[n], dtype=float) for n in names if n in targets}
    missing = [n for n in names if n not in out]
    if not missing:
        return out
    a, b = names[0], names[1]
    la, lb = camera_lens(model, a), camera_lens(model, b)
    ta = out[a] if la is None else la.undistort(out[a])
    tb = out[b] if lb is None else lb.undistort(out[b])
    both = np.isfinite(ta).all(-1) & np.isfinite(tb).all(-1)
    X = triangulate(model.camera(a), model.camera(b), ta[both], tb[both])
    for name in missing:
        t = np.full((model.n_markers, 2), np.nan)
        m = X @ model.camera(name).T
        uv = m[:, :2] / m[:, 2:]
        lens = camera_lens(model, name)
        t[both] = uv if lens is None else lens.distort(uv)
        out[name] = t
    return out


def _outside(model: ProjectiveModel, name: str, target: np.ndarray) -> str | None:
    """Why the camera ``name`` cannot see its given target (M, 2) — a point outside its image —
    in words; None when it can (`projkin.control.targets.target_refusal`'s test)."""
    t = np.asarray(target, dtype=float)
    if t.shape != (model.n_markers, 2):
        return f"target_{name}: expected shape ({model.n_markers}, 2), got {t.shape}"
    out = outside_images(t[None], model.image_size)[0]
    if not out.any():
        return None
    m = int(np.flatnonzero(out)[0])
    w, h = model.image_size
    return (
        f"target_{name}: marker {m} at ({t[m, 0]:.1f}, {t[m, 1]:.1f}) is outside the {w}x{h} image: "
        f"that camera cannot see it ({int(out.sum())} target point(s) outside)"
    )


@dataclass
class MultiCameraServo:
    """A servo over every camera of the model, one `Servo` per pair (see the module's note).

    Args:
        model: the model (two or more cameras).
        targets: (M, 2) target pixels per camera name; a camera after the first two without
            one gets the first two's, transferred (`transferred_targets`); one given with a
            point outside its image is refused (ValueError), as for the first two.
        config: the servo's settings (every pair's).
    """

    model: ProjectiveModel
    targets: dict[str, np.ndarray]
    config: ServoConfig = field(default_factory=ServoConfig)
    active: tuple[str, str] = ("", "")

    def __post_init__(self) -> None:
        names = list(self.model.camera_names)
        for name in names[2:]:
            refusal = None if name not in self.targets else _outside(self.model, name, self.targets[name])
            if refusal is not None:
                raise ValueError(refusal)  # a target the camera cannot see, as for the first two
        self.targets = transferred_targets(self.model, self.targets)
        self.pairs: dict[tuple[str, str], Servo] = {}
        for a, b in itertools.combinations(names, 2):
            try:
                self.pairs[(a, b)] = Servo(pair_model(self.model, a, b), self.targets[a], self.targets[b], self.config)
            except ValueError:
                if (a, b) == (names[0], names[1]):
                    raise  # the first two cameras' target must be usable, as with two cameras
        self.active = (names[0], names[1])

    @property
    def primary(self) -> Servo:
        return self.pairs[(self.model.camera_names[0], self.model.camera_names[1])]

    def choose(self, points: dict[str, np.ndarray]) -> tuple[str, str]:
        """The pair to serve this period: the current one while both its cameras see at least
        ``min_markers`` markers with a target, else the pair whose worse camera sees most (the
        first two on a tie)."""
        need = self.config.min_markers

        def seen(name: str) -> int:
            x = points.get(name)
            return 0 if x is None else int((np.isfinite(x).all(-1) & np.isfinite(self.targets[name]).all(-1)).sum())

        if all(seen(n) >= need for n in self.active) and self.active in self.pairs:
            return self.active
        first = (self.model.camera_names[0], self.model.camera_names[1])
        best = max(self.pairs, key=lambda p: (min(seen(p[0]), seen(p[1])), p == first))
        return best if min(seen(best[0]), seen(best[1])) >= need else first

    def step(self, q: np.ndarray, points: dict[str, np.ndarray], t=None, t_image=None) -> ServoCommand:
        """One period from the reading q (n,) and each camera's measured points (M, 2) (NaN:
        lost; a camera missing from ``points`` has lost them all)."""
        M = self.model.n_markers
        lost = np.full((M, 2), np.nan)
        pair = self.choose(points)
        self.active = pair
        servo = self.pairs[pair]
        cmd = servo.step(q, points.get(pair[0], lost), points.get(pair[1], lost), t=t, t_image=t_image)
        for other, s in self.pairs.items():
            if other != pair:
                s.response.record(q, cmd.qdot)  # the motion in flight, for a later switch
        if pair != (self.model.camera_names[0], self.model.camera_names[1]):
            cmd.reason = f"{cmd.reason} (cameras {pair[0]} and {pair[1]})"
        return cmd

    def hold(self) -> None:
        for s in self.pairs.values():
            s.hold()

    @property
    def target_left(self) -> np.ndarray:
        """(M, 2) the first camera's (pinhole) targets, as `Servo` holds them."""
        return self.primary.target_left

    @property
    def target_right(self) -> np.ndarray:
        """(M, 2) the second camera's (pinhole) targets."""
        return self.primary.target_right

    def replace_camera(self, name: str, P: np.ndarray, goal_points: np.ndarray) -> None:
        """The camera ``name`` re-estimated as P (3, 4) (`camera_watch`): in the model and in every
        pair's servo with it, its targets the goal's points (M, 4; NaN: unknown) seen by P."""
        names = self.model.camera_names
        c = names.index(name)
        if c >= 2:
            self.model.more_cameras[name] = P
        else:
            setattr(self.model, "P_left" if c == 0 else "P_right", P)
        known = np.isfinite(goal_points).all(-1)
        for (a, b), servo in self.pairs.items():
            if name not in (a, b):
                continue
            slot = "left" if name == a else "right"
            setattr(servo.model, f"P_{slot}", P)
            target = getattr(servo, f"target_{slot}").copy()
            m = goal_points[known] @ P.T
            target[known] = m[:, :2] / m[:, 2:]
            setattr(servo, f"target_{slot}", target)
