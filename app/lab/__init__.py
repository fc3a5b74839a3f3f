"""The lab's engine (no GUI): a simulated arm and stereo rig, the camera pipeline, and the state
machine that runs trial motions, fits the projective model and servos. :class:`Lab` is its
facade; ``app.server`` draws it with Viser, ``app.headless`` scripts it."""

from app.lab.engine import (
    MAX_LAG_S,
    MAX_UPLOAD_BYTES,
    RACE_THRESHOLDS_PX,
    VISIBILITY_MARGIN_PX,
    Lab,
    blur_lag,
    camera_period,
    camera_summary,
    check_upload_size,
    first_motion,
    periods_to,
    playback_factor,
    race_rows,
)

__all__ = ["Lab", "MAX_LAG_S", "MAX_UPLOAD_BYTES", "RACE_THRESHOLDS_PX", "VISIBILITY_MARGIN_PX", "blur_lag",
           "camera_period", "camera_summary", "check_upload_size", "first_motion", "periods_to",
           "playback_factor", "race_rows"]
