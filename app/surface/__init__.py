"""Surface engine: depth refinement (refine), projection area (area)."""
