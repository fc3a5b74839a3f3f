"""The model's geometry: the maths of projective kinematics (docs/method.md §2–5, §9, §10).

Where the paper's equations live:

- ``stereo``: the projective frame of a stereo pair, canonical cameras, triangulation, Sampson
  distances (§2, §7.2–7.3; eq 5 is the unknown ``H_PE`` this frame hides).
- ``rotations``: projective rotations ``Ĥ = H_J Ĵ H_J⁻¹``, their closed-form exponential and
  chart, and their linear initialisation from one trial motion (eq 11–15, §3).
- ``translations``: projective translations, a slide's rank-1 operator (§9).
- ``joints``: a joint's kind (revolute or prismatic) and the exponentials of both (eq 13, §3, §9).
- ``kinematics``: the forward kinematics ``H(q) = exp(q₁Ĥ₁)…exp(qₙĤₙ)`` (eq 10) and the transfer
  of the operators to zero (eq 16, §4).
- ``jacobian``: the motor–image Jacobian (eq 19–24, §5).
- ``camera``: lens distortion, the division model and its pairs (§10).
- ``resection``: a camera fitted to known points of the frame (the model's markers H(q) M, §12).
- ``quadric``: a frame from the dual absolute quadric (§6, §7 step 1).
- ``checks``: argument checks shared by the geometry's users.

The names most code needs are re-exported here.
"""

from projkin.geometry.camera import Lens, LensPair
from projkin.geometry.jacobian import image_jacobian
from projkin.geometry.kinematics import forward, predict, predict_images

__all__ = ["Lens", "LensPair", "forward", "image_jacobian", "predict", "predict_images"]
