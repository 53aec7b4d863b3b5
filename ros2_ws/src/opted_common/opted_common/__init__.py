"""The project's common library: atomic writes, repository paths, run folders, checkpoints, CSV
logs, timing, numba's cache, and (under `ros`) the ROS helpers every node uses. It imports no
other project package except the interfaces."""
from opted_common import numba_cache

numba_cache.configure()
