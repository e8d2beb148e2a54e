"""SITL stub: a MAVLink fixed-wing vehicle with ArduPlane conventions (never imports gcs_guidance)."""
