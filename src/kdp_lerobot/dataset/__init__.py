"""Recording expert episodes into LeRobot datasets."""
