"""The model package: geometry, point clouds, the network and the detection pipeline."""
