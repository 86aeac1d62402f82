"""The PyBullet harness: scenes, cameras, the Panda hand, the clutter-removal benchmark, data generation."""
