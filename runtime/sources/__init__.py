"""Where scenes come from: COLMAP conversion (undistortion, view selection), structure from motion, input detection."""
