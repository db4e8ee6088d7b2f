"""The second stage: feature-metric refinement of a planar pose (PixLoc reduced to 3 DOF with stereo depth)."""
