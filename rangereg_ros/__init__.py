"""rangereg_ros: range-scan registration for ROS 2 (the core never imports ROS)."""

import os

__version__ = '0.1.0'

# numba's OpenMP threads (the parallel kernels) sleep as soon as a kernel ends instead of
# spinning for libgomp's default of a few hundred thousand iterations: on a 2-core machine the
# spinning thread took the second core from what runs between kernels (scipy's query threads,
# the node's DDS threads, a peer in the same process). Measured with bench/odometry.py's
# scenes and the real outdoor pair run alone (ms a scan): street 12.6 -> 11.3, pair 7.9 ->
# 7.0 (median), indoor unchanged. It has to be set before libgomp loads; an explicit setting
# of the user's wins.
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
