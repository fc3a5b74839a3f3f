"""Estimation: the model from trial motions (docs/method.md §7, §10, §11).

Where the paper's equations live:

- ``calibration``: the whole fit (§7): the stereo frame, step 1 per joint (eq 26), the chain with
  the markers fixed (eq 27) and then free (eq 28), the cost of eq 29, and the transfer of the
  operators to zero (eq 16).
- ``bundle``: the chain's least-squares problem with analytic Jacobians and the rigidity prior
  (eq 26–29, §7.5–7.6).
- ``uncertainty``: the model's covariance and the predicted image error (§11).
- ``plan``: trial motions designed from a model's uncertainty (§11).
- ``resection``: a moved or added camera fitted to the model's markers H(q) M (eq 10, §12).
- ``more_cameras``: the cameras after the first two in the same bundle (§12).

The names most code needs are re-exported here.
"""

from projkin.estimation.calibration import calibrate, calibrate_pinhole
from projkin.estimation.plan import PlanConfig, plan_trials
from projkin.estimation.uncertainty import fit_uncertainty

__all__ = ["PlanConfig", "calibrate", "calibrate_pinhole", "fit_uncertainty", "plan_trials"]
