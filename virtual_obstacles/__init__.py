"""Virtual obstacles: scenario files, obstacle solids and the synthetic TTC camera."""
