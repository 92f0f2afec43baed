"""Sonar SLAM: dead reckoning, CFAR features, scan registration, PCM-checked loop closures,
GTSAM iSAM2 and a globally deformable occupancy map (the paper's Sec. IV-A, after Bruce)."""
