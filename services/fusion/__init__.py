"""Fusion service: orientation per sensor (VQF or the unit's own), the session clock per unit,
sensor assignment, static-pose calibration (paper eq. 1-13) and segment orientations per bed.

Pure cores (numpy in/out, no Zenoh): `clock`, `filters`, `device`, `calibration`,
`assignment`, `segments`, `engine`. The Zenoh edge is `service`; `app`, `calibrate` and
`assign` are the `kinestream fusion|calibrate|assign` commands.
"""
