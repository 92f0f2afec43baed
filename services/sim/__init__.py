"""The simulator: world geometry, a 3-DOF RexROV2-class vehicle, imaging sonar, DVL and IMU.
The clock master of every run it takes part in."""
