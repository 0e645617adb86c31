"""The pre-warp: geometric (ray-surface intersection, default) and the paper's method.

    from app.warp import GeometricWarper, PaperWarper, ContentGrid, Orthographic, Perspective, make_warper
"""

from app.warp.intersect import DepthMapSurface, intersect_rays
from app.warp.prewarp import (ContentGrid, GeometricWarper, Orthographic, PaperWarper, Perspective, make_warper,
                              pick_step)

__all__ = ["ContentGrid", "DepthMapSurface", "GeometricWarper", "Orthographic", "PaperWarper", "Perspective",
           "intersect_rays", "make_warper", "pick_step"]
