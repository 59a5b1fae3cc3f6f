"""Depth cameras: the interface (`base`), the simulated D435i (`sim`), RealSense (`realsense`)."""
