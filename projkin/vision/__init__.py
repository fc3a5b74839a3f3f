"""Vision: markers in images (docs/method.md §7.1, the features of the fit) and recorded images.

- ``blobs``: bright blobs on a dark background, found by threshold and measured by a sub-pixel,
  intensity-weighted centroid; markers kept in order by their predictions (tracking).
- ``discs``: disc markers, their centroids corrected for perspective (the pole of the plate's
  vanishing line).
- ``tags``: ArUco tags, their corners refined against the tag's template; tags through motion
  blur found by their dark mass near their prediction (``TagTracker``).
- ``images``: trials from recorded images (an index of image files, docs/interface.md).

The detectors' public names (the former ``projkin.vision``) are re-exported here.
"""

from projkin.vision.blobs import (
    DetectorConfig,
    MarkerTracker,
    assign_blobs,
    detect_markers,
    find_blobs,
    local_threshold,
)
from projkin.vision.discs import (
    blob_conic,
    conic_centre,
    correct_disc_centres,
    detect_discs,
    pole,
    vanishing_line_from_discs,
    vanishing_line_from_plane,
)
from projkin.vision.tags import (
    TagTracker,
    aruco_dictionary,
    detect_tags,
    find_tags,
    refine_tag_corners,
    tag_corners,
    tag_template,
)

__all__ = [
    "DetectorConfig",
    "find_blobs",
    "detect_markers",
    "local_threshold",
    "assign_blobs",
    "MarkerTracker",
    "blob_conic",
    "conic_centre",
    "pole",
    "vanishing_line_from_discs",
    "vanishing_line_from_plane",
    "correct_disc_centres",
    "detect_discs",
    "aruco_dictionary",
    "detect_tags",
    "find_tags",
    "tag_template",
    "refine_tag_corners",
    "tag_corners",
    "TagTracker",
]
