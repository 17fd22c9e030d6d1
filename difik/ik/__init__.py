"""Inverse kinematics: batched numerical IK and the CasADi/IPOPT baseline."""
