"""Free-floating 7-DOF space manipulator: kinematics, collision, potential field, env (NumPy)."""
