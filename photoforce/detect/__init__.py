"""Detection: disks in the particle image, straight walls, and the ``edge`` flags.

The public face of the stage; :mod:`photoforce.detect.disks` says how disks are
found (gradient votes, rim fits along rays, size classes),
:mod:`photoforce.detect.rims` how a rim is located and a circle fitted robustly,
:mod:`photoforce.detect.walls` how wall faces and cut disks are judged. Every
threshold is a ratio to something the image measures itself, set in the scene's
``[detect]`` table (:class:`photoforce.config.DetectOptions`).
"""

from photoforce.detect.disks import detect_disks, image_levels
from photoforce.detect.frame import detect_frame, detect_walls
from photoforce.detect.walls import mark_edges

__all__ = ["detect_disks", "detect_frame", "detect_walls", "image_levels", "mark_edges"]
