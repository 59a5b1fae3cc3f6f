"""Camera rig motion: the axis interface, its drivers, and the rules every motion follows."""
