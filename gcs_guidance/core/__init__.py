"""Pure planning core: numpy/scipy only, no I/O, no clocks (time is passed in)."""
