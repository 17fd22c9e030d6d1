"""Neural FK and IK models trained against the kinematic chain."""
