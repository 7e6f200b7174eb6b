"""The world: geometry, maps, the study's scenarios and the gymnasium environment (numpy/numba, no torch)."""
