"""State estimation for the IBVS controller (error-state EKF; its linear Kalman step on filterpy)."""
