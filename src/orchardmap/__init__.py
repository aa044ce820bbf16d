"""orchardmap: georeferenced 3D voxel canopy prescription maps from a LiDAR + RTK orchard drive."""

import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = ["__version__"]
