"""State estimation for the IBVS controller (error-state EKF; its linear algebra checked against filterpy)."""
