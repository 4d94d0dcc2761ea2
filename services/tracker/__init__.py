"""The tracker: constant-velocity Kalman tracks from raw and corrected plots."""
