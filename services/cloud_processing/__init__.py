"""Cloud processing: joins each frame's depth with its detections' masks and turns every fruit into a
filtered, voxelised, 200-point cloud (``preprocess.preprocess_fruit``).

Inputs: ``frame`` (all of them, to cache depth; bounded) and ``detections`` (its worker key).
Output: ``clouds`` dispatched to one live grasp-estimation worker. Fruits without a usable cloud are
listed as rejected with a reason; a frame with none left is reported dropped (``no_valid_cloud``).
"""
