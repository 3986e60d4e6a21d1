"""The simulated robot: physics of containers and grasps, the camera, and the app that writes
a dataset of ROS 2 bags like NICOL's. Knows nothing of ingestion or training."""
