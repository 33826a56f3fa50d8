"""rangereg_ros: range-scan registration for ROS 2 (the core never imports ROS)."""

import os

__version__ = '0.1.0'

# numba's OpenMP threads spin for about 10,000 turns of libgomp's wait loop after a parallel
# kernel (0.33 ms here), then sleep. libgomp's default (300,000 turns, 3-5 ms) kept the second
# core from what runs between kernels (scipy's query threads, the node's DDS threads, a peer
# in the same process): with it, street 12.6 ms a scan, 11.3 with the threads sleeping at once
# (OMP_WAIT_POLICY=PASSIVE, session 8). But a sleeping thread takes about 35 us to wake, and
# an ICP iteration runs 3-5 short kernels with Python between them: the short spin keeps the
# threads awake across an iteration, and bench/odometry.py went from PASSIVE to this, ratio
# to kiss-icp in the same process, three alternated runs each: the simulated street 0.58-0.64
# -> 0.54-0.56, the hall 0.17-0.20 -> 0.15-0.16, the real outdoor pair 1.64-1.72 ->
# 1.38-1.46, the real car pair 1.03-1.07 -> 0.94-0.97. It has to be set before libgomp
# loads; a user's OMP_WAIT_POLICY or GOMP_SPINCOUNT wins (GOMP_SPINCOUNT would override
# their wait policy, so it is set only when neither is).
if 'OMP_WAIT_POLICY' not in os.environ and 'GOMP_SPINCOUNT' not in os.environ:
    os.environ['GOMP_SPINCOUNT'] = '10000'
