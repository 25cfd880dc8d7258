"""The framework: stage declarations, the artifact catalog and store, the runner, profiles. Knows nothing of KITTI or networks; imports only fileio."""
