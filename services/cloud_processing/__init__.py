"""Cloud processing: turns every detected fruit (its mask and the depth pixels under its box, both riding on
the Detections) into a filtered, voxelised, 200-point cloud (``preprocess.preprocess_fruit``).

Input: ``detections`` only (its worker key): the frame itself never comes here.
Output: ``clouds`` dispatched to one live grasp-estimation worker. Fruits without a usable cloud are
listed as rejected with a reason; a frame with none left is reported dropped (``no_valid_cloud``).
"""
