"""The two-link arm: the plant vector's layout (`plant`) and its kinematics and dynamics as
numba kernels (`model`), one source for every process. Import the module you need: importing
this package does not load numba."""
