"""The GUI's help texts: what each folder does, in the paper's equations (docs/method.md)."""

HELP_TRIALS = (
    "Each joint moves alone about the reference configuration Q while the others stay put; "
    "its markers trace arcs of circles (the paper's Fig 2). In the projective frame the motion "
    "is a *projective rotation* H(θ) = I + sin θ Ĥ + (1 − cos θ) Ĥ² (eq 13), "
    "Ĥ = H_J Ĵ H_J⁻¹ (eq 14). The planner widens each motion up to the span, within the joint "
    "limits and with every marker in view: wider motions pin Ĥ down better. *Plan trial motions* "
    "records a short probe motion, fits it, and places each joint's positions where they make the "
    "next fit predict best (`projkin plan`, docs/method.md §11)."
)
HELP_FIT = (
    "Stereo: F and a projective frame from all correspondences, P = [I|0], P' = [[e']ₓF | e']. "
    "Step 1 (eq 26): each joint alone, markers fixed. Step 2 (eq 27): the whole chain "
    "H(q) = exp(q₁Ĥ₁)…exp(qₙĤₙ) (eq 10, 16). Step 3 (eq 28): markers free. All minimise "
    "pixel distances (eq 29). *Held-out* = median error on views not used in the fit."
)
HELP_TARGET = (
    "Targets s* are where the markers appear when the arm stands at a goal configuration "
    "(teach by showing); the servo never sees the goal angles."
)
HELP_SERVO = (
    "Eq 25: q̇ = −λ J⁺ (s − s*) with J = J_G(PM) P [Ĥ₁(q)M … Ĥₙ(q)M] (eq 21–24), the "
    "motor–image Jacobian of the projective model; damped J⁺ near singularities. The model law "
    "moves towards the configuration whose predicted images ŝ(q*) equal ŝ(q) − (s − s*) (image-"
    "space inverse kinematics on H(q)M₀), a fraction λ·dt of the way per period. Adaptive gain "
    "λ(x) = (λ₀ − λ∞) exp(−λ'₀ x / (λ₀ − λ∞)) + λ∞."
)
HELP_METRIC = (
    "All operators share one projective-to-metric map: their ±i eigenvectors lie on the plane "
    "at infinity and on the absolute conic (docs/method.md §6). Fixing both upgrades the model to "
    "metric up to scale: axis angles, link lengths (largest = 1), DH rows and both cameras' K, "
    "refined by a metric bundle adjustment — shown beside the simulator's truth."
)
HELP_BUMP = (
    "A knocked tripod: Bump a camera turns one camera by a few degrees and moves it a few "
    "centimetres; the model's predictions (cyan) drift off the detected markers (green). "
    "Re-register cameras fits the moved camera anew by one resection from the views seen since "
    "(a target's goal, the servo's periods): the markers H(q) M are known points of the model's "
    "frame, so no trial motion is needed (docs/method.md §12)."
)
HELP_METHOD = (
    "Switch methods on the same target: projkin's laws use only the fitted projective model; "
    "calibrated IBVS is given the true intrinsics, camera poses and kinematics; Broyden probes "
    "each joint, then updates its Jacobian from the motion it sees. **Race all methods** runs "
    "all four from the same start on the same target, one after the other, with the same gains "
    "(the paper's Fig 6 compares gains the same way)."
)
HELP_PLAYBACK = (
    "The servo runs at the plant's rate (one period of dt = 0.1 s, 10 Hz, as the paper's rig) "
    "times the playback speed. After a run, drag the **Timeline** to replay it: the arm, both "
    "images, the trail and the plots follow."
)
HELP_FRAME = (
    "Green: markers triangulated from the detections; cyan: the model's H(q)M₀; orange: joint "
    "axes, the kernels of Ĥᵢ(q); grey: the true axes. The projective frame differs from the "
    "world by an unknown 4×4 (eq 5): one is fitted here *only to draw it* on the arm."
)
