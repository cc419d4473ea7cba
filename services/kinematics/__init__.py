"""Kinematics service: joint angles per analytical unit of motion (paper stage 4), functional
calibration of the elbow frame, exercise analytics.

Pure cores (numpy in/out, no Zenoh; the quaternion maths is `schemas.quat`): `angles`, `align`,
`functional`, `analytics`, `pipeline` (one bed), `engine` (all beds, bytes in/out). The Zenoh
edge is `service`; `app` is the `kinestream kinematics` command.
"""
