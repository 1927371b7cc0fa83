"""State estimation for the IBVS controller (EKF on filterpy)."""
