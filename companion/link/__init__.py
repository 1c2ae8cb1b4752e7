"""The autopilot link: MAVLink to a PX4-style autopilot. All NED/geodetic conversion happens here."""
