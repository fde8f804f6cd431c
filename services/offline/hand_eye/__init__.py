"""``pomona calibrate hand-eye``: the camera's ``T_base_camera`` from a ChArUco board and the arm's poses (data, solver, report)."""
