"""The synthetic KITTI world: procedural scenes rendered by ray casting, a simulated LiDAR, KITTI labels and exact GT."""
