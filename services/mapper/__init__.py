"""The virtual-map builder: a 2x2 position covariance for every coarse cell, from a SLAM graph."""
