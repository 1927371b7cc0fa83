"""The in-process closed loop and the estimator's evaluation: the flight code flown against the simulator."""
